defaults:
  - adaptpool
  - _self_
eps: 0.25

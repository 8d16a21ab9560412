defaults:
  - adaptpool
  - _self_
eps: 1

# AdaptPool_0.25 (the paper): the 81 best responses of Theta_0.25, nearest-neighbour pick.
defaults:
  - adaptpool
  - _self_
eps: 0.25

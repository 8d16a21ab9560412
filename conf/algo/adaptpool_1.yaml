# AdaptPool_1 (the paper): the 9 best responses of Theta_1 = {-1, 0, 1}^2, nearest-neighbour pick.
defaults:
  - adaptpool
  - _self_
eps: 1

# AdaptPool_eps: a pool of best responses over the grid Theta_eps, nearest-neighbour pick.
# Any eps that divides 2: python train.py algo=adaptpool algo.eps=0.5
name: adaptpool_${.eps}
eps: 0.25
train:
  _target_: rp_torchrl.algos.adaptpool
  eps: ${..eps}

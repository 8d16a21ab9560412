# TorchRL's TensorboardLogger; events go to <run folder>/tensorboard.
backend: tensorboard

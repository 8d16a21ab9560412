# TorchRL's CSVLogger; files go to <run folder>/tensorboard.
backend: csv

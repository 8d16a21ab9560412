# Weights & Biases through TorchRL's WandbLogger, offline by default: no account or network needed.
# The run lands in <run folder>/wandb; `wandb sync <that folder>` uploads it later. Needs pip install -e '.[wandb]'.
backend: wandb
offline: true        # false: log online (needs `wandb login`)
project: rp_torchrl

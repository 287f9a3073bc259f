# Weights & Biases (the default logger): offline unless WANDB_MODE says otherwise; `wandb sync` later.
name: wandb
project: stprune
mode: offline

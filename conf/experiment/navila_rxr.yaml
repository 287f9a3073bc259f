# @package _global_
# NaVILA on RxR-CE val_unseen as its authors evaluate it: English (en-US) instructions only (their
# rxr_baselines/navila.yaml; VLN-CE's own RxR set is [en-US, en-IN]), in float16 (their loader,
# llava/model/builder.py), on a GPU; the checkpoint folder is yours:
#   python eval/run.py +experiment=navila_rxr model.checkpoint=/ckpt/navila-llama3-8b-8f pruner=ours ratio=0.9
# The authors ran habitat-sim / habitat-lab 0.1.7; this env is 0.2.4 (docs/habitat_gpu.md, "Protocol notes").
defaults:
  - override /model: navila
  - override /dataset: rxr
  - override /env: habitat

model:
  dtype: float16
  device: cuda
dataset:
  languages: [en-US]

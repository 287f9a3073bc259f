# Generated R2R-like episodes in MiniWorld houses (6-12 m, goal in another room); pair with env=miniworld.
name: miniworld_r2r
loader: miniworld   # eval.datasets registry
split: val_unseen   # train | val_seen | val_unseen (disjoint house seeds for val_unseen)
count: 30
style: r2r

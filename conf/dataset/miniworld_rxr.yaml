# Generated RxR-like episodes (12-30 m through several rooms, ~130-word instructions with turns, distances
# and passed landmarks); pair with env=miniworld.
name: miniworld_rxr
loader: miniworld   # eval.datasets registry
split: val_unseen
count: 30
style: rxr

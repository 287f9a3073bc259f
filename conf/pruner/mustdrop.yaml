# MustDrop (2024): vision-encoding stage, the most uniform non-overlapping windows merged into one token each.
name: mustdrop
window: auto         # 3 x 3 where the token grid divides by 3 (27 x 27), else 2 x 2 (the zoo agent's 8 x 8); or [h, w]
threshold: 0.6       # used only without a budget; with one, the top windows by score are merged

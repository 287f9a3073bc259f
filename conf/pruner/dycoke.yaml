# DyCoke (CVPR 2025): temporal token merging over the history frames and the current frame (stage 1); every other
# frame keeps the per-frame budget of tokens least similar to its reference frame, the others keep all.
name: dycoke

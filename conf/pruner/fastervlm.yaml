# FasterVLM (2024): top-k [CLS] attention before the projector; SigLIP has no [CLS], so the attention each token
# receives in the tower's last layer stands in for its row.
name: fastervlm
history_budget: per_frame

# `ours` with importance: attention, the SigLIP attention each token receives in place of Eq. 1's global-token cosine.
name: ours_attention
history_budget: pooled   # one joint selection over all T*N history tokens; or per_frame
alpha: 0.5               # I_final = I * (alpha + (1 - alpha) * R)
eps: 1.0e-6              # min-max normalisation of the importance signal
importance: attention

# The paper's method: A-MMR on the current frame (Eqs. 1-2), query-guided A-MMR on history (Eqs. 3-4).
name: ours
history_budget: pooled   # one joint selection over all T*N history tokens; or per_frame
alpha: 0.5               # I_final = I * (alpha + (1 - alpha) * R)
eps: 1.0e-6              # min-max normalisation of the importance signal (Eq. 1)
importance: global_cosine   # or attention | pooler (I of Eq. 1: cosine to the mean-patch global token;
                            # min-max of the tower attention each token receives; cosine to the pooling head's output)

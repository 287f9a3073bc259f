# FastVID (2025): dynamic temporal segments, salient tokens by attention, density-based spatio-temporal merging.
name: fastvid
dyseg_c: 8          # segments at most (capped at the clip's frames)
dyseg_tau: 0.9      # a segment also ends where consecutive frames' global cosine falls below this
stprune_d: 0.4      # share of each frame's budget given to merged anchors (the rest: salient tokens)
dtm_p: 4            # anchor frames every dtm_p frames of a segment
dtm_beta: 0.6       # an anchor keeps at least this weight when merged

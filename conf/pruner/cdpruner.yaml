# CDPruner (NeurIPS 2025): conditional DPP, greedy MAP over projected tokens, instruction-conditioned relevance.
name: cdpruner
history_budget: per_frame
relevance: instruction   # projected tokens vs the LLM's instruction embeddings (no CLIP text tower); or none (r = 1)

# DART (2025): duplication-aware pruning inside the LLM; after layer K-1 (K = 2) keep the visual tokens least
# similar to 4 image + 4 text pivots (largest key L1 norms), token_topk = budget // 8 per pivot.
name: dart
layer: 1           # 0-indexed decoder layer after which it prunes (upstream K = 2; LightCompress pruning_loc 5)
pivot_image: 4
pivot_text: 4

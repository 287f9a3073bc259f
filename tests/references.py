"""Independent float64 references (numpy, plain loops) for the pruner functions.

Written from the paper's equations and the upstream descriptions, not from `pruners/`: one
sample at a time, explicit loops over greedy steps and candidates.
"""

from __future__ import annotations

import math

import numpy as np


def cos_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """cos(a_i, b_j) = a.b / (|a| |b|), 0 when either vector is zero."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    na, nb = np.linalg.norm(a, axis=1), np.linalg.norm(b, axis=1)
    out = np.zeros((len(a), len(b)))
    for i in range(len(a)):
        if na[i] == 0:
            continue
        for j in np.nonzero(nb)[0]:
            out[i, j] = (a[i] / na[i]) @ (b[j] / nb[j])
    return snap(out)


def cos_fast(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Same as cos_matrix, vectorised (used where the loop version would be slow)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    na = np.linalg.norm(a, axis=1, keepdims=True)
    nb = np.linalg.norm(b, axis=1, keepdims=True)
    an = np.divide(a, na, out=np.zeros_like(a), where=na > 0)
    bn = np.divide(b, nb, out=np.zeros_like(b), where=nb > 0)
    return snap(an @ bn.T)


def snap(c: np.ndarray) -> np.ndarray:
    """Cosines within 64 ulps of 1 are duplicates: exactly 1 (the rule pruners/_common.py documents)."""
    return np.where(c >= 1.0 - 64 * np.finfo(np.float64).eps, 1.0, c)


def base_importance(f: np.ndarray, g: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    a = cos_fast(f, g[None])[:, 0]
    return (a - a.min()) / (a.max() - a.min() + eps)


def argmax_first(values) -> int:
    best, arg = -math.inf, -1
    for i, v in enumerate(values):
        if v > best:
            best, arg = v, i
    return arg


def greedy_mmr(sim: np.ndarray, weight: np.ndarray, first: int, k: int) -> list[int]:
    """Pick `first`, then argmax over unpicked of w_i * (1 - max_{j picked} sim_ij)."""
    picked, seen = [first], {first}
    max_sim = sim[:, first].copy()
    while len(picked) < k:
        best, arg = -math.inf, -1
        for i in range(len(weight)):
            if i in seen:
                continue
            s = weight[i] * (1.0 - max_sim[i])
            if s > best:
                best, arg = s, i
        picked.append(arg)
        seen.add(arg)
        max_sim = np.maximum(max_sim, sim[:, arg])
    return picked


def a_mmr(f: np.ndarray, importance: np.ndarray, k: int) -> list[int]:
    return greedy_mmr(cos_fast(f, f), importance, argmax_first(importance), k)


def query_guided(f: np.ndarray, importance: np.ndarray, q: np.ndarray, alpha: float = 0.5) -> np.ndarray:
    r = cos_fast(f, q).max(axis=1)
    return importance * (alpha + (1 - alpha) * r)


def divprune(f: np.ndarray, k: int) -> list[int]:
    sim = cos_fast(f, f)
    n = len(f)
    if n == 1:
        return [0]
    nearest = [min(1.0 - sim[i, j] for i in range(n) if i != j) for j in range(n)]
    return greedy_mmr(sim, np.ones(n), argmax_first(nearest), k)


def order_desc(values) -> list[int]:
    """Indices by descending value, ties to the lowest index."""
    return sorted(range(len(values)), key=lambda i: (-values[i], i))


def vispruner(f: np.ndarray, attention: np.ndarray, k: int, important_ratio: float = 0.5) -> list[int]:
    sim = cos_fast(f, f)
    order = order_desc(list(attention))
    k_imp = int(k * important_ratio)
    k_div = k - k_imp
    residual = order[k_imp:]
    while k_div > 0 and len(residual) > k_div:
        a, b = residual[0::2], residual[1::2]
        drop = min(8, len(residual) - k_div, len(a))
        red = [max(sim[i, j] for j in b) for i in a]
        ranked = order_desc(red)
        residual = [a[i] for i in ranked[drop:]] + b
    return order[:k_imp] + residual[:k_div]


def siglip_scores(attn: np.ndarray) -> np.ndarray:
    """attn (H, N, N): mean over queries, then over heads."""
    h, n, _ = attn.shape
    per_head = np.array([[sum(attn[x, q, j] for q in range(n)) / n for j in range(n)] for x in range(h)])
    return per_head.mean(axis=0)


def raters(visual: np.ndarray, text: np.ndarray) -> list[int]:
    logits = visual @ text.T
    p = np.exp(logits - logits.max(axis=1, keepdims=True))
    p = p / p.sum(axis=1, keepdims=True)
    score = p.mean(axis=0)
    return [t for t in range(len(score)) if score[t] > score.mean()]


def relevance(attn: np.ndarray, rater_rows: list[int]) -> np.ndarray:
    """attn (H, T, V)."""
    heads = attn.mean(axis=0)
    return np.mean([heads[t] for t in rater_rows], axis=0)


def merge_into_kept(f: np.ndarray, kept: list[int]) -> np.ndarray:
    sim = cos_fast(f, f[kept])
    groups = {c: [f[kept[c]]] for c in range(len(kept))}
    for i in range(len(f)):
        if i in kept:
            continue
        groups[argmax_first(sim[i])].append(f[i])
    return np.stack([np.mean(groups[c], axis=0) for c in range(len(kept))])


def visionzip(f: np.ndarray, attention: np.ndarray, dominant: int, contextual: int):
    order = order_desc(list(attention))
    dom = order[:dominant]
    rest = sorted(order[dominant:])
    tokens = {i: f[i] for i in dom}
    if contextual:
        step = max(1, len(rest) // contextual)
        target_pos = list(range(0, len(rest), step))[:contextual]
        targets = [rest[p] for p in target_pos]
        others = [rest[p] for p in range(len(rest)) if p not in target_pos]
        members = {t: [] for t in targets}
        if others:
            sim = cos_fast(f[others], f[targets])
            for row, i in enumerate(others):
                members[targets[argmax_first(sim[row])]].append(f[i])
        for t in targets:
            tokens[t] = f[t] + (np.mean(members[t], axis=0) if members[t] else 0.0)
    kept = sorted(tokens)
    return kept, np.stack([tokens[i] for i in kept])


def cluster_and_merge(x: np.ndarray, c: int) -> np.ndarray:
    p, dim = x.shape
    dist = np.array([[np.linalg.norm(x[i] - x[j]) / math.sqrt(dim) for j in range(p)] for i in range(p)])
    density = np.array([math.exp(-np.mean(np.sort(dist[i])[:c] ** 2)) for i in range(p)])
    dmax = dist.max()
    delta = []
    for i in range(p):
        denser = [j for j in range(p) if density[j] > density[i] or (density[j] == density[i] and j < i)]
        delta.append(min(dist[i, j] for j in denser) if denser else dmax)
    centres = order_desc(list(np.array(delta) * density))[:c]
    owner = [centres.index(i) if i in centres else argmax_first([-dist[ct, i] for ct in centres]) for i in range(p)]
    return np.stack([sum(x[i] for i in range(p) if owner[i] == m) / (owner.count(m) + 1e-6) for m in range(c)])


def tome(f: np.ndarray, k: int):
    """ToMe passes: groups of original tokens, A = even / B = odd positions of the sequence, each A
    group linked to its most similar B group (group means), the top-r links merged, the unmerged A
    groups (by descending link similarity) then B form the next sequence."""
    groups, roots = [[i] for i in range(len(f))], list(range(len(f)))
    while len(groups) > k:
        m = len(groups)
        r = min(m - k, m // 2)
        means = np.stack([f[g].mean(axis=0) for g in groups])
        a, b = list(range(0, m, 2)), list(range(1, m, 2))
        sim = cos_matrix(means[a], means[b])
        link = [argmax_first(sim[i]) for i in range(len(a))]
        order = order_desc([sim[i, link[i]] for i in range(len(a))])
        merged_b = [list(groups[j]) for j in b]
        for i in order[:r]:
            merged_b[link[i]] += groups[a[i]]
        groups = [groups[a[i]] for i in order[r:]] + merged_b
        roots = [roots[a[i]] for i in order[r:]] + [roots[j] for j in b]
    by_root = sorted(range(len(roots)), key=lambda g: roots[g])
    return [roots[g] for g in by_root], np.stack([f[groups[g]].mean(axis=0) for g in by_root])


def vector_cos(a: np.ndarray, b: np.ndarray) -> float:
    """Cosine of two vectors by plain sums; 0 when either is zero; within 64 ulps of 1 counts as 1."""
    na, nb = math.sqrt(float(np.dot(a, a))), math.sqrt(float(np.dot(b, b)))
    if na == 0.0 or nb == 0.0:
        return 0.0
    c = float(np.dot(a, b)) / (na * nb)
    return 1.0 if c >= 1.0 - 64 * np.finfo(np.float64).eps else c

"""A plain sequential numpy implementation of Alg. 1 for one chain (the search's reference).

It is fed the uniforms the JAX kernel draws (through the kernel's own draw functions and
key schedule) and a θ oracle, and repeats the algorithm's arithmetic in numpy, one
iteration at a time, with Python control flow.
"""

from __future__ import annotations

import numpy as np
from scipy.special import expit

from fsjax import search


def uniform_index(u, n):
    return min(int(np.floor(np.float32(u) * np.float32(n))), int(n) - 1)


def chain_uniforms(key, num_levels, settings, num_fingers):
    """The uniforms one chain of the kernel consumes, level by level."""
    k_init, per_level = search._level_keys(key, num_levels, settings.max_iter)
    init = np.asarray(search._draw_init(k_init, num_fingers))
    levels = []
    for k_ext, k_steps in per_level:
        ext = np.asarray(search._draw_extend(k_ext, settings.max_children, num_fingers))
        steps = np.stack([np.asarray(search._draw_step(k)) for k in k_steps])
        levels.append((ext, steps))
    return init, levels


def alg1(data, theta_fn, uniforms, settings, num_fingers, zeta):
    """Alg. 1 of the paper for one chain; returns the final units and the θ trace."""
    size = np.asarray(data.size)
    cs, cc = np.asarray(data.child_start), np.asarray(data.child_count)
    ns, nc = np.asarray(data.nbr_start), np.asarray(data.nbr_count)
    num_levels = len(size)
    init_u, per_level = uniforms
    trace = []
    units = None
    theta = None
    for level in range(num_levels - 1, -1, -1):
        ext_u, step_u = per_level[level]
        if level == num_levels - 1:  # line 3: random from S_{l-1}
            units = [uniform_index(u, size[level]) for u in init_u]
            theta = theta_fn(level, units)
        else:  # line 5: argmax over child combinations
            starts = [cs[level + 1][j] for j in units]
            counts = [cc[level + 1][j] for j in units]
            total = int(np.prod([int(c) for c in counts]))
            if total <= settings.max_children:
                combos = []
                for b in range(total):
                    digits, rest = [], b
                    for c in counts:
                        digits.append(rest % c)
                        rest //= c
                    combos.append(digits)
            else:
                combos = [[uniform_index(ext_u[b, k], counts[k]) for k in range(num_fingers)]
                          for b in range(settings.max_children)]
            best, best_theta = None, -np.inf
            for digits in combos:
                cand = [int(s + d) for s, d in zip(starts, digits)]
                t = theta_fn(level, cand)
                if t > best_theta:
                    best, best_theta = cand, t
            units, theta = best, best_theta
        for it in range(settings.max_iter):  # lines 7-12
            u_f, u_n, u_a = step_u[it]
            finger = uniform_index(u_f, num_fingers)
            node = units[finger]
            start, count = int(ns[level][node]), int(nc[level][node])
            if count > 1:
                cand = start + uniform_index(u_n, count - 1)
                if cand >= node:
                    cand += 1
            else:
                cand = node
            proposal = list(units)
            proposal[finger] = cand
            t_new = theta_fn(level, proposal)
            prob = expit(np.float32((np.float32(t_new) - np.float32(theta)) / np.float32(zeta)))
            if prob >= u_a:  # Eq. (6)
                units, theta = proposal, t_new
            trace.append(theta)
    return np.asarray(units), np.asarray(trace, np.float32)

"""The puppet's skeleton (issue 33): one tree rule for the build and the deformation model,
tested against the two implementations it replaced (slow, obviously correct references)."""

from __future__ import annotations

import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pytest

from neuralpuppet.puppet.build import kinematic_parents
from neuralpuppet.puppet.skeleton import hang_parts, kinematic_tree


def _search_tree_reference(part: np.ndarray, K: int, joints: np.ndarray):
    """deform/search.py's tree before issue 33: (order, parent, pivot, roots)."""
    adj = {k: {} for k in range(K)}
    for p, q in joints.reshape(-1, 2):
        a, b = int(part[p]), int(part[q])
        adj[a].setdefault(b, int(q))
        adj[b].setdefault(a, int(p))
    counts = np.bincount(part, minlength=K)
    ranked = sorted(range(K), key=lambda k: (-len(adj[k]), -counts[k]))
    parent, pivot, order, roots = {}, {}, [], []
    for r in ranked:
        if r in parent or counts[r] == 0:
            continue
        roots.append(r)
        parent[r] = None
        i = len(order)
        order.append(r)
        while i < len(order):
            a = order[i]
            i += 1
            for b in sorted(adj[a]):
                if b not in parent:
                    parent[b], pivot[b] = a, adj[a][b]
                    order.append(b)
    return order, parent, pivot, roots


def _build_tree_reference(overlaps, areas):
    """puppet/build.py's kinematic_parents before issue 33."""
    K = len(areas)
    adj = {k: {} for k in range(K)}
    for a, b, p, n in overlaps:
        adj[a][b] = adj[b][a] = (a, b, p, n)
    parents, seen = {}, set()
    for root in sorted(range(K), key=lambda k: (-len(adj[k]), -areas[k])):
        if root in seen:
            continue
        seen.add(root)
        frontier = [root]
        while frontier:
            nxt = {}
            for u in frontier:
                for v, e in adj[u].items():
                    if v in seen:
                        continue
                    if v not in nxt or e[3] > nxt[v][1][3]:
                        nxt[v] = (u, e)
            for v in sorted(nxt):
                seen.add(v)
                parents[v] = nxt[v]
            frontier = sorted(nxt)
    return parents


def _random_puppet(rng, K: int, J: int):
    part = np.sort(rng.integers(0, K, 6 * K))
    part[:K] = np.arange(K)  # every part has a vertex
    part = np.sort(part)
    joints = []
    for _ in range(J):
        a, b = rng.choice(K, 2, replace=False)
        joints.append((rng.choice(np.nonzero(part == a)[0]), rng.choice(np.nonzero(part == b)[0])))
    return SimpleNamespace(vertex_part=part, part_names=[f"p{k}" for k in range(K)],
                           joints=np.asarray(joints, np.int64).reshape(-1, 2))


@pytest.mark.parametrize("seed", range(20))
def test_the_tree_over_joints_is_the_search_s_tree(seed):
    rng = np.random.default_rng(seed)
    P = _random_puppet(rng, K=int(rng.integers(2, 12)), J=int(rng.integers(0, 16)))
    tree = kinematic_tree(P)
    order, parent, pivot, roots = _search_tree_reference(P.vertex_part, len(P.part_names), P.joints)
    assert (list(tree.order), tree.parent, tree.pivot, list(tree.roots)) == (order, parent, pivot, roots)
    assert tree.root == roots[0]
    for k in tree.order:  # a part moves with itself and everything below it
        below = {int(c) for c in np.unique(P.vertex_part[tree.moves[k]])}
        assert k in below and all(tree.parent[c] in below for c in below - {k})


@pytest.mark.parametrize("seed", range(20))
def test_the_tree_over_overlaps_is_the_build_s_tree(seed):
    rng = np.random.default_rng(100 + seed)
    K = int(rng.integers(2, 12))
    masks = [np.zeros(int(rng.integers(1, 400)), bool) for _ in range(K)]
    for m in masks:
        m[: int(rng.integers(1, len(m) + 1))] = True
    pairs = {tuple(sorted(rng.choice(K, 2, replace=False).tolist())) for _ in range(int(rng.integers(0, 20)))}
    weights = rng.permutation(1000)[:len(pairs)] + 1  # distinct overlap sizes: no ties
    overlaps = [(a, b, np.array([a, b], float), int(w)) for (a, b), w in zip(sorted(pairs), weights)]
    got = kinematic_parents(overlaps, masks)
    want = _build_tree_reference(overlaps, [int(m.sum()) for m in masks])
    assert {v: (u, e[:2]) for v, (u, e) in got.items()} == {v: (u, e[:2]) for v, (u, e) in want.items()}


def test_hang_parts_small_cases():
    # a chain 0 - 1 - 2 and a lone part 3: rooted at 1 (two links), 3 its own root
    adj = [{1: (0.0, "a")}, {0: (0.0, "b"), 2: (0.0, "c")}, {1: (0.0, "d")}, {}]
    order, parent, via, roots = hang_parts(adj, [5, 5, 5, 2])
    assert order == [1, 0, 2, 3] and parent == {1: None, 0: 1, 2: 1, 3: None} and via == {0: "b", 2: "c"}
    assert roots == [1, 3]
    # a part of size 0 is no root; the heavier link wins a tie in hinge count
    adj = [{1: (1.0, "01"), 2: (1.0, "02")}, {0: (1.0, "10"), 3: (1.0, "13")}, {0: (1.0, "20"), 3: (9.0, "23")},
           {1: (1.0, "31"), 2: (9.0, "32")}, {}]
    order, parent, via, roots = hang_parts(adj, [4, 3, 3, 3, 0])
    assert parent[3] == 2 and via[3] == "23" and 4 not in parent and roots == [0]


def test_the_skeleton_needs_no_torch():
    code = "import sys, neuralpuppet.puppet.skeleton; print('torch' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip() == "False"

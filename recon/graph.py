"""Disjoint sets (union–find), for connected parts of match graphs and tracks, and match-graph statistics."""

from __future__ import annotations

from collections.abc import Hashable, Iterable

import numpy as np

from recon.config import GeometryOptions
from recon.io.database import TwoViewConfig


class UnionFind:
    """Disjoint sets over hashable nodes, with path halving and union by size (ties: the first root)."""

    def __init__(self, nodes: Iterable[Hashable]):
        self.parent = {n: n for n in nodes}
        self.size = {n: 1 for n in self.parent}

    def find(self, node: Hashable) -> Hashable:
        parent = self.parent
        while parent[node] != node:
            parent[node] = parent[parent[node]]
            node = parent[node]
        return node

    def union(self, a: Hashable, b: Hashable) -> Hashable:
        """Join the sets of ``a`` and ``b``; returns the root of the joined set."""
        ra, rb = self.find(a), self.find(b)
        if ra == rb:
            return ra
        if self.size[ra] < self.size[rb]:
            ra, rb = rb, ra
        self.parent[rb] = ra
        self.size[ra] += self.size.pop(rb)
        return ra

    def groups(self) -> list[list]:
        """The sets, each in the order its nodes were given, in the order of their first node."""
        out: dict = {}
        for n in self.parent:
            out.setdefault(self.find(n), []).append(n)
        return list(out.values())


def match_graph_statistics(geoms: dict, image_ids: list[int], opts: GeometryOptions) -> dict:
    """Pairs tried and verified, inliers per verified pair (median, p10), configurations, components."""
    verified = {k: g for k, g in geoms.items()
                if g.config != TwoViewConfig.DEGENERATE and len(g.inliers) >= opts.min_num_inliers}
    inliers = np.array([len(g.inliers) for g in verified.values()])
    sizes = sorted(connected_component_sizes(image_ids, list(verified)), reverse=True)
    configs: dict[str, int] = {}
    for g in geoms.values():
        name = TwoViewConfig(g.config).name.lower()
        configs[name] = configs.get(name, 0) + 1
    return {
        "pairs_tried": len(geoms),
        "pairs_verified": len(verified),
        "inliers_median": float(np.median(inliers)) if len(inliers) else 0.0,
        "inliers_p10": float(np.percentile(inliers, 10)) if len(inliers) else 0.0,
        "connected_components": len(sizes),
        "component_sizes": sizes,
        "configurations": configs,
    }


def connected_component_sizes(nodes: list, edges: list[tuple]) -> list[int]:
    """Sizes of the connected components of an undirected graph."""
    sets = UnionFind(nodes)
    for a, b in edges:
        sets.union(a, b)
    return [len(g) for g in sets.groups()]

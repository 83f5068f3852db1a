"""Disjoint sets (union–find), for connected parts of match graphs and tracks."""

from __future__ import annotations

from collections.abc import Hashable, Iterable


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

"""Small pytree helpers for the run axis R (sweeps stack states and hparams on axis 0)."""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp


def stack(trees: Sequence):
    """[tree_0, ..., tree_{R-1}] -> one tree whose leaves have a leading axis R."""
    if not trees:
        raise ValueError("stack needs at least one pytree")
    return jax.tree.map(lambda *xs: jnp.stack(xs), *trees)


def index(tree, i):
    """Leaf-wise ``x[i]``: one run out of a stacked tree."""
    return jax.tree.map(lambda x: x[i], tree)


def concat(*trees):
    """Leaf-wise concatenation on axis 0: trees [B1, ...], [B2, ...], ... -> [B1 + B2 + ..., ...]."""
    return jax.tree.map(lambda *xs: jnp.concatenate(xs), *trees)

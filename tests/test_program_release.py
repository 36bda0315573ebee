"""The suite's release of compiled programs near the memory-map limit (conftest.py): each
XLA:CPU executable holds memory maps of its own, which a long-lived worker must give back."""

import functools

import conftest
import jax
import jax.numpy as jnp
import pytest
from conftest import clear_cached_programs


@functools.cache
def _program(i: int):
    return jax.jit(lambda x: jnp.sin(x) * i + 1.0)


def _maps() -> int:
    return conftest.memory_maps()[0]


@pytest.mark.skipif(conftest.memory_maps() is None, reason="counts Linux's memory maps")
def test_clearing_frees_the_memory_maps_of_cached_programs():
    before = _maps()
    for i in range(100):
        _program(i)(jnp.ones(3)).block_until_ready()
    grown = _maps() - before
    assert grown > 200, grown  # the executables' own maps
    clear_cached_programs()
    assert _program.cache_info().currsize == 0
    assert _maps() - before < grown / 4, (grown, _maps() - before)


def test_programs_are_released_only_past_a_third_of_the_map_limit(monkeypatch):
    cleared = []
    monkeypatch.setattr(conftest, "clear_cached_programs", lambda: cleared.append(1))
    for maps, released in [((21_842, 65_530), False), ((21_843, 65_530), True), (None, False)]:
        monkeypatch.setattr(conftest, "memory_maps", lambda maps=maps: maps)
        assert conftest.release_near_the_map_limit() is released
    assert cleared == [1]

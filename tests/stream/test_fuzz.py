"""Fuzzing the decoder: hypothesis-generated and mutated inputs never crash, hang or allocate beyond the cap."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from echoguide.stream import codec as c
from echoguide.stream.fuzz import check_input, fuzz_decoder, mutate, seed_corpus

CAP = 1 << 16
CORPUS = seed_corpus()


@settings(max_examples=1500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=400), st.integers(0, 2**32 - 1))
def test_random_bytes(data, seed):
    check_input(data, np.random.default_rng(seed), cap=CAP)


@settings(max_examples=2500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.integers(0, len(CORPUS) - 1), st.integers(0, 2**32 - 1),
       st.lists(st.tuples(st.integers(0, 4000), st.integers(0, 255)), max_size=8),
       st.integers(0, 5000))
@pytest.mark.slow
def test_mutated_messages(index, seed, edits, cut):
    rng = np.random.default_rng(seed)
    data = bytearray(mutate(CORPUS[index], rng, CORPUS))
    for pos, value in edits:  # hypothesis-chosen byte overwrites on top of the mutation
        if data:
            data[pos % len(data)] = value
    check_input(bytes(data[:cut] if cut < len(data) else data), rng, cap=CAP)


def test_seeded_mutational_fuzzer_quick():
    result = fuzz_decoder(3000, seed=1, cap=CAP)
    assert result["failures"] == 0 and result["largest_allocation_bytes"] <= CAP
    assert result["decoded_as_valid"] >= len(CORPUS)  # the seeds themselves decode


def test_no_allocation_beyond_cap_measured_by_tracemalloc():
    rng = np.random.default_rng(7)
    inputs = [mutate(CORPUS[i % len(CORPUS)], rng, CORPUS) for i in range(300)]
    huge = bytearray(CORPUS[3])
    huge[42:50] = (2**40).to_bytes(8, "big")
    inputs.append(bytes(huge))
    tracemalloc.start()
    try:
        tracemalloc.reset_peak()
        for data in inputs:
            try:
                c.MessageReader(max_body_bytes=CAP).feed(data)
            except c.ProtocolError:
                pass
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < CAP + (1 << 20), peak  # the cap plus interpreter overhead, never the declared 2**40

import pytest

from memvln_edge.memory import (
    IMMEDIATE,
    LONG,
    SHORT,
    EpisodicMemory,
    select_frames,
    tokens_per_frame,
    visual_token_budget,
)
from memvln_edge.spec import PyramidConfig


@pytest.mark.parametrize(
    "counts, resolutions",
    [((8, 0, 0), (512, 256, 128)), ((6, 4, 16), (512, 256, 128)), ((4, 8, 32), (512, 256, 128))],
)
def test_paper_configs_cost_2048_tokens(counts, resolutions):
    assert visual_token_budget(PyramidConfig(counts, resolutions)) == 2048


def test_tokens_per_frame():
    assert [tokens_per_frame(r) for r in (512, 256, 128, 32)] == [256, 64, 16, 1]
    with pytest.raises(ValueError):
        tokens_per_frame(100)


def test_ascending_tiers_by_age():
    p = PyramidConfig((4, 8, 32), (512, 256, 128))
    sel = select_frames(100, p)
    assert [s.frame for s in sel if s.tier == IMMEDIATE] == [96, 97, 98, 99]
    assert [s.frame for s in sel if s.tier == SHORT] == list(range(88, 96))
    long = [s.frame for s in sel if s.tier == LONG]
    # 88 older frames, 32 slots: stride 4 -> 0, 4, ..., 84 (22 frames), first frame kept
    assert long == list(range(0, 88, 4))
    assert [s.frame for s in sel] == sorted(s.frame for s in sel)
    assert {s.resolution for s in sel if s.tier == LONG} == {128}


def test_short_history_uses_what_exists():
    p = PyramidConfig((4, 8, 32), (512, 256, 128))
    assert [(s.frame, s.tier) for s in select_frames(3, p)] == [(0, 0), (1, 0), (2, 0)]
    sel = select_frames(6, p)
    assert [(s.frame, s.tier) for s in sel] == [(0, 1), (1, 1), (2, 0), (3, 0), (4, 0), (5, 0)]
    assert select_frames(0, p) == []


def test_descending_keeps_first_frames_sharp_and_newest():
    p = PyramidConfig((2, 2, 4), (96, 64, 32), variant="descending")
    sel = select_frames(30, p)
    assert [s.frame for s in sel if s.tier == IMMEDIATE] == [0, 1]
    assert [s.frame for s in sel if s.tier == SHORT] == [2, 3]
    long = [s.frame for s in sel if s.tier == LONG]
    assert len(long) <= 4 and long[0] == 4 and long[-1] == 29


def test_u_shaped_sharp_at_both_ends():
    p = PyramidConfig((4, 4, 8), (96, 64, 32), variant="u_shaped")
    sel = select_frames(50, p)
    tiers = [s.tier for s in sel]
    assert tiers[:2] == [IMMEDIATE, IMMEDIATE] and tiers[-2:] == [IMMEDIATE, IMMEDIATE]
    assert sel[-1].frame == 49 and sel[0].frame == 0
    assert sum(t == LONG for t in tiers) <= 8


@pytest.mark.parametrize("variant", ["ascending", "descending", "u_shaped"])
@pytest.mark.parametrize("sampling", ["stride", "window"])
def test_memory_is_bounded_and_never_needs_a_dropped_frame(variant, sampling):
    p = PyramidConfig((4, 8, 32), (512, 256, 128), variant=variant, long_term_sampling=sampling)
    mem = EpisodicMemory(p)
    for t in range(1000):
        sel = mem.push(f"frame{t}")  # raises RuntimeError if a dropped frame were needed
        assert len(mem) <= sum(p.counts)
        assert len(sel) == min(t + 1, sum(p.counts)) or sampling == "stride"
        assert sel[-1].frame == t or variant == "descending"
        assert any(s.frame == t for s in sel)  # the current frame is always seen
        assert visual_token_budget(p) >= sum(tokens_per_frame(s.resolution) for s in sel)
        assert mem[sel[0].frame] == f"frame{sel[0].frame}"
    assert mem.history_len == 1000


def test_stride_long_tier_is_append_only_between_doublings():
    p = PyramidConfig((4, 8, 32), (512, 256, 128))
    changed = 0
    prev = None
    for t in range(1, 600):
        long = [s.frame for s in select_frames(t, p) if s.tier == LONG]
        if prev is not None and long[: len(prev)] != prev:
            changed += 1
        prev = long
    # the prefix of the long tier is rewritten only when the stride doubles (log2 of the history)
    assert changed <= 6


def test_window_sampling_keeps_most_recent():
    p = PyramidConfig((1, 1, 3), (64, 64, 32), long_term_sampling="window")
    assert [s.frame for s in select_frames(10, p)] == [5, 6, 7, 8, 9]

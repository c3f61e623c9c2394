"""Tone matching (`semlaps.tone`): the statistics, the range of a set of sequences, the
mapping of a sequence outside the range, and the shipped LPN's use of it."""

from __future__ import annotations

import numpy as np
import pytest

from semlaps.synthetic import SyntheticSequence
from semlaps.tone import ToneMatch, ToneRange, ToneStatistics, tone_range

RANGE = ToneRange(brightness=(150.0, 190.0), contrast=(20.0, 40.0))


def _images(seed: int, n: int, low: int, high: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.integers(low, high + 1, size=(24, 32, 3), dtype=np.uint8) for _ in range(n)]


def test_statistics_are_those_of_all_pixel_values_together():
    images = _images(1, 3, 0, 255) + [np.full((5, 7, 3), 255, np.uint8)]
    s = ToneStatistics()
    for im in images:
        s.add(im)
    every = np.concatenate([im.reshape(-1) for im in images]).astype(np.float64)
    assert s.count == every.size
    assert s.brightness == pytest.approx(every.mean(), rel=1e-12)
    assert s.contrast == pytest.approx(every.std(), rel=1e-9)


def test_the_range_spans_the_sequences_each_measured_on_every_nth_frame():
    seqs = [SyntheticSequence(seed=s, frames=20, width=64, height=48) for s in (3, 4, 5)]
    stats = []
    for seq in seqs:
        values = np.concatenate([seq[i].color.reshape(-1) for i in range(0, 20, 5)]).astype(np.float64)
        stats.append((values.mean(), values.std()))
    b, c = np.array(stats).T
    r = tone_range(seqs, every=5)
    np.testing.assert_allclose(r.brightness, (b.min(), b.max()), rtol=1e-9)
    np.testing.assert_allclose(r.contrast, (c.min(), c.max()), rtol=1e-9)
    assert r.brightness[0] < r.brightness[1]  # three rooms, three palettes
    assert ToneRange.from_dict(r.to_dict()) == ToneRange(
        *(tuple(round(x, 2) for x in v) for v in (r.brightness, r.contrast))
    )
    with pytest.raises(ValueError, match="no sequences"):
        tone_range([])


def test_a_sequence_within_the_range_is_left_as_it_is():
    match = ToneMatch(RANGE)
    for im in _images(2, 4, 110, 230):  # uniform on 110..230: mean 170, std 35
        assert match(im) is im
    assert match.gain_offset() == (1.0, 0.0)


def test_a_dark_harsh_sequence_is_brought_to_the_nearest_edge_of_the_range():
    """Uniform values on 0..200 (mean 100, std 58): below the brightness range and above
    the contrast range, so each image is mapped with the gain 40 / std and the offset
    that takes the mean to 150, the statistics being those of all images so far."""
    match = ToneMatch(RANGE)
    seen = ToneStatistics()
    outputs = []
    for im in _images(3, 3, 0, 200):
        seen.add(im)
        gain = 40.0 / seen.contrast
        offset = 150.0 - gain * seen.brightness
        out = match(im)
        assert match.gain_offset() == pytest.approx((gain, offset))
        np.testing.assert_array_equal(out, np.clip(np.round(im.astype(np.float32) * gain + offset), 0, 255))
        outputs.append(out)
    # Nothing was clipped at 0 or 255, so the output sequence has the edge's statistics.
    values = np.concatenate([o.reshape(-1) for o in outputs]).astype(np.float64)
    assert values.mean() == pytest.approx(150.0, abs=0.6) and values.std() == pytest.approx(40.0, abs=0.6)


def test_an_image_of_one_grey_only_moves_in_brightness():
    match = ToneMatch(RANGE)
    out = match(np.full((4, 4, 3), 30, np.uint8))
    assert np.all(out == 150)


def test_bad_ranges_are_refused():
    with pytest.raises(ValueError, match="brightness"):
        ToneRange((190.0, 150.0), (20.0, 40.0))
    with pytest.raises(ValueError, match="contrast"):
        ToneRange((150.0, 190.0), (-1.0, 40.0))
    with pytest.raises(ValueError, match="not a tone range"):
        ToneRange.from_dict({"brightness": [1.0]})


def test_the_shipped_lpn_matches_the_tone_of_a_dark_sequence_and_can_be_told_not_to():
    """The shipped LPN's export records the range of its 40 training rooms; a frame far
    darker than them reaches the network brightened, and with `tone_match=False` as
    it is. A synthetic room like those it was trained on reaches it unchanged."""
    from semlaps.runtime import LPNRuntime

    rt = LPNRuntime(views=1)
    lo, hi = rt.tone.target.brightness
    assert 130 < lo < hi < 200
    f = SyntheticSequence(seed=7, frames=1, width=320, height=240)[0]
    dark = (f.color // 2).astype(np.uint8)
    rgb = rt._prepare(dark, f.depth, f.intrinsics)[0]
    assert 255 * rgb.mean() == pytest.approx(lo, abs=1.0)
    plain = LPNRuntime(views=1, tone_match=False)._prepare(dark, f.depth, f.intrinsics)[0]
    np.testing.assert_array_equal(plain[0], dark.transpose(2, 0, 1) / np.float32(255))
    room = LPNRuntime(views=1)._prepare(f.color, f.depth, f.intrinsics)[0]
    np.testing.assert_array_equal(room[0], f.color.transpose(2, 0, 1) / np.float32(255))

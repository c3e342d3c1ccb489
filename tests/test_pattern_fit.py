"""The pattern fit (refine stage, `refine_pattern_fit`): once a tag has read, its corners fitted under the
whole marker's forward model. Ground truth from tagsight.synth: it must sharpen small blurred tags, leave
sharp ones as the edges put them, and decline clipped paper, where it was measured to be biased."""

from __future__ import annotations

import numpy as np
import pytest

import tagsight
from tagsight import synth


def _gray(im):
    return im if im.ndim == 2 else (im[..., :3] @ np.array([0.114, 0.587, 0.299])).round().astype(np.uint8)


def _errors(preset, n, seed, family, **kw):
    """Corner RMS error (px) of each true tag found with its right ID, per detector setting."""
    frames = list(synth.make_dataset(preset, n, seed=seed, marker=family))
    out = {}
    for on in (True, False):
        det = tagsight.Detector(family=family, threads=1, refine_pattern_fit=on, **kw)
        errs = []
        for im, truth in frames:
            dets = det.detect(_gray(im))
            for t in truth["tags"]:
                tc = np.asarray(t["corners"])
                best = None
                for d in dets:
                    if d.id != t["id"]:
                        continue
                    # The truth's corner order is the render's; the marker's own is compared up to rotation.
                    e = min(float(np.sqrt(((np.roll(np.asarray(d.corners), k, 0) - tc) ** 2).sum(1).mean()))
                            for k in range(4))
                    if e < 0.25 * t["side_px"] and (best is None or e < best):
                        best = e
                errs.append(np.nan if best is None else best)
        out[on] = np.array(errs)
    both = np.isfinite(out[True]) & np.isfinite(out[False])
    assert both.sum() >= 0.8 * len(both), "too few tags found to compare"
    return out[True][both], out[False][both]


@pytest.mark.parametrize("family", ["course", "tag36h11"])
def test_pattern_fit_sharpens_small_blurred_tags(family):
    # `hard`: 14-40 px tags, Gaussian blur up to 1.5 px, noise up to 8, JPEG. The bench measures about 2x
    # (course) and 3.5x (tag36h11) smaller median errors; require 1.6x.
    on, off = _errors("hard", 40, 11, family)
    assert np.median(on) < np.median(off) / 1.6, (np.median(on), np.median(off))
    assert np.percentile(on, 90) < np.percentile(off, 90), (np.percentile(on, 90), np.percentile(off, 90))


def test_pattern_fit_leaves_sharp_tags_to_the_edges():
    # Large sharp tags: the edges alone place the corners to better than `refine_pattern_min_sigma`, so the
    # fit does not run and the corners are the same.
    on, off = _errors("standard", 12, 11, "course")
    assert np.mean(on == off) >= 0.9
    assert np.median(on) <= np.median(off) * 1.05


def test_pattern_fit_declines_clipped_paper():
    # Over-exposed, streaked paper (the model lacks the streak): every corner is the edges' own.
    on, off = _errors("overexposed_motion", 12, 11, "course")
    np.testing.assert_array_equal(on, off)


def test_cli_no_pattern_fit_flag(tmp_path):
    # The fit is on by default; `tagsight detect --no-pattern-fit` keeps the edges' corners: on small blurred
    # tags the default's corners are closer to the truth than those, summed over a few frames.
    import json
    import subprocess
    import sys

    from PIL import Image

    err = {False: 0.0, True: 0.0}
    n = 0
    for k, (im, truth) in enumerate(synth.make_dataset("hard", 6, seed=11)):
        path = tmp_path / f"f{k}.png"
        Image.fromarray(_gray(im)).save(path)
        t = truth["tags"][0]
        got = {}
        for flag in (False, True):
            cmd = [sys.executable, "-m", "tagsight", "detect", "--json", str(path)] + ([] if flag else ["--no-pattern-fit"])
            out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
            dets = [d for d in json.loads(out.splitlines()[0])["detections"] if d["id"] == t["id"]]
            got[flag] = np.asarray(dets[0]["corners"]) if dets else None
        if got[False] is None or got[True] is None:
            continue
        n += 1
        for flag in (False, True):
            err[flag] += float(np.sqrt(((got[flag] - np.asarray(t["corners"])) ** 2).sum(1).mean()))
    assert n >= 4
    assert err[True] < 0.8 * err[False], err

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


def _large_low_contrast(n, seed=5):
    """tag36h11 markers of 90-220 px on grey, ink 60-100 and paper 150-190, blur 1-2 px, noise 3-6: large
    tags whose edges alone are noisy enough for the fit to run, with more edge pixels than its budget."""
    w, h = 1280, 720
    K = tagsight.default_camera(w, h)
    rng = np.random.default_rng(seed)
    for i in range(n):
        s = synth.random_sheet(rng, K, w, h, (90, 220), 40)
        s["black"], s["white"] = float(rng.uniform(60, 100)), float(rng.uniform(150, 190))
        s["pattern"] = synth.tag36h11_pattern(s["id"])
        img, truth = synth.render_scene(w, h, K, [s], background=128, gaussian_blur=float(rng.uniform(1.0, 2.0)),
                                        noise_sigma=float(rng.uniform(3, 6)), seed=i)
        yield _gray(img), truth["tags"][0]


def test_pattern_fit_on_large_low_contrast_tags_and_its_pixel_budget():
    # Measured on 80 such renders: corner RMS median 0.069 px from the edges, 0.036 with the fit at its
    # default 1500 pixels, 0.047 at 1000, 0.057 at 700 (the budget is not free time: see README, Known
    # limits). Required here on 24: the fit at least 1.5x better than the edges, and the default budget
    # better than 700 pixels.
    frames = list(_large_low_contrast(24))

    def median_error(**kw):
        det = tagsight.Detector(family="tag36h11", threads=1, **kw)
        errs = []
        for g, t in frames:
            tc = np.asarray(t["corners"])
            es = [min(float(np.sqrt(((np.roll(np.asarray(d.corners), k, 0) - tc) ** 2).sum(1).mean()))
                      for k in range(4)) for d in det.detect(g) if d.id == t["id"]]
            assert es and min(es) < 3, "tag not found"
            errs.append(min(es))
        return float(np.median(errs))

    edges, fit, small = (median_error(refine_pattern_fit=False), median_error(),
                         median_error(refine_pattern_max_pixels=700))
    assert fit < edges / 1.5, (fit, edges)
    assert fit < small, (fit, small)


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

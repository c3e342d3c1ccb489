"""The bindings' contract: any strides, no crash when another thread mutates an argument, clear errors
(MemoryError for impossible sizes), every detector parameter from the Rust defaults."""

import threading

import numpy as np
import pytest

import tagsight
from tagsight import _core, synth


def test_homographies_take_any_memory_order():
    rng = np.random.default_rng(3)
    src = rng.uniform(0, 1, (50, 4, 2)) + np.array([[0, 0], [1, 0], [1, 1], [0, 1]])
    dst = rng.uniform(100, 900, (50, 4, 2))
    ref = tagsight.homographies(np.ascontiguousarray(src), np.ascontiguousarray(dst))
    for f in (np.asfortranarray, lambda a: a[:, ::-1][:, ::-1], lambda a: np.swapaxes(np.swapaxes(a, 0, 1).copy(), 0, 1)):
        got = tagsight.homographies(f(src), f(dst))
        assert np.allclose(got, ref, rtol=1e-12, atol=1e-12)
    # Fortran order was read as C order before (entries off by hundreds).
    assert np.allclose(tagsight.homographies(np.asfortranarray(src), np.asfortranarray(dst)), ref)
    got32 = tagsight.homographies(np.asfortranarray(src.astype(np.float32)), np.asfortranarray(dst.astype(np.float32)))
    assert np.allclose(got32, ref, rtol=1e-3)


def _scene(w=640, h=480):
    K = tagsight.default_camera(w, h)
    R, t = synth.random_tag_pose(K, w, h, side_px_range=(120, 160), max_tilt_deg=30, rng=1)
    return synth.render_scene(w, h, K, [dict(id=5, R=R, t=t)], background=150, seed=2)


def test_resizing_an_image_in_another_thread_does_not_crash_detect():
    img, _ = _scene()
    det = tagsight.Detector(threads=1)
    errors, stop = [], threading.Event()

    def resize():
        while not stop.is_set():
            a = np.array(img, copy=True)
            t = threading.Thread(target=lambda: det.detect(a))
            t.start()
            try:
                a.resize((8, 8, 3), refcheck=False)  # frees the buffer unless the borrow guards it
            except ValueError as e:
                errors.append(e)
            t.join()

    th = threading.Thread(target=resize)
    th.start()
    import time

    time.sleep(1.5)
    stop.set()
    th.join()
    # Resizing while borrowed is refused; resizing after the call returns works (both happen).
    assert errors and "referenced" in str(errors[0])


def test_resizing_a_canvas_in_another_thread_is_refused():
    import time

    frame = np.zeros((1080, 1920, 3), np.uint8)
    H = np.array([[400.0, 30, 500], [-20, 410, 300], [0.0001, 0.0002, 1]])
    tpl = np.full((512, 512, 3), 200, np.uint8)
    refused = 0
    t = threading.Thread(target=lambda: [tagsight.overlay(frame, H, tpl, inplace=True) for _ in range(100)])
    t.start()
    time.sleep(0.01)
    while t.is_alive():
        try:
            frame.resize((4, 4, 3), refcheck=False)  # would free the buffer being drawn on
            break
        except ValueError:
            refused += 1
    t.join()
    assert refused > 0


def test_impossible_sizes_raise_memory_error():
    img = np.zeros((10, 10), np.uint8)
    with pytest.raises(MemoryError, match="resize_area"):
        _core.resize_area(img, 10**6, 10**6)
    with pytest.raises(MemoryError):
        _core.resize_area(img, 2**62, 2**62)


def test_detector_takes_every_parameter_by_name():
    docs = tagsight.Detector.param_docs()
    names = [n for n, _, _ in docs]
    assert {"decimate", "min_tag_size", "threads", "threshold_tile_size", "quad_min_side", "refine_search_radius",
            "decode_min_contrast"} <= set(names)
    assert all(doc for _, _, doc in docs), [n for n, _, d in docs if not d]
    d = tagsight.Detector()
    assert list(d.params) == names and d.params == {n: v for n, v, _ in docs}
    # Round trip: every parameter set to its own value gives the same detector.
    assert tagsight.Detector(**d.params).params == d.params
    d2 = tagsight.Detector(threshold_tile_size=4, quad_min_fill=0.8, decode_min_contrast=25)
    assert (d2.params["threshold_tile_size"], d2.params["quad_min_fill"], d2.params["decode_min_contrast"]) == (4, 0.8, 25.0)
    assert repr(d2) == "Detector(threshold_tile_size=4, quad_min_fill=0.8, decode_min_contrast=25.0)"
    with pytest.raises(ValueError, match='unknown parameter "tile_sise".*threshold_tile_size'):
        tagsight.Detector(tile_sise=3)
    with pytest.raises(ValueError, match="decimate"):
        tagsight.Detector(decimate=99999999999999999999)
    with pytest.raises(ValueError, match="threshold_min_contrast must be an integer in 0..=255"):
        tagsight.Detector(threshold_min_contrast=300)
    with pytest.raises(ValueError, match="refine_edges must be True or False"):
        tagsight.Detector(refine_edges=1)
    with pytest.raises(TypeError, match="min_tag_size must be a number"):
        tagsight.Detector(min_tag_size="big")


def test_thread_count_is_bounded():
    with pytest.raises(ValueError, match="threads must be 0"):
        tagsight.Detector(threads=10000)
    tagsight.Detector(threads=4)


def test_quad_min_side_is_honoured():
    # It was ignored: min(max(a, b), a) is always a.
    img, truth = _scene()
    side = np.linalg.norm(np.diff(truth["tags"][0]["corners"], axis=0), axis=1).min()
    assert len(tagsight.Detector().detect(img)) == 1
    assert tagsight.Detector(quad_min_side=side / 2 * 1.3).detect(img) == []


def test_detect_near_finds_the_tag_in_a_window_in_image_coordinates():
    img, truth = _scene()
    c = np.asarray(truth["tags"][0]["corners"])
    near = tagsight.Detector().detect_near(img, c + 5.0)
    full = tagsight.Detector().detect(img)
    assert len(near) == 1 and near[0].id == 5
    # The window shifts the decimated grid, so the coarse corners (and the refinement's start) differ a
    # little; both end within hundredths of a pixel of the truth.
    assert np.abs(near[0].corners - c).max() < 0.05 and np.abs(full[0].corners - c).max() < 0.05
    assert np.allclose(near[0].homography, tagsight.square_homography(near[0].corners), rtol=1e-9)
    # A window that cuts the tag reports nothing; one far away neither.
    assert tagsight.Detector().detect_near(img, c[[0, 0, 0, 0]] + [[0, 0], [5, 0], [5, 5], [0, 5]], grow=0.0) == []
    assert tagsight.Detector().detect_near(img, np.array([[0, 0], [5, 0], [5, 5], [0, 5]]) + 400.0) == []

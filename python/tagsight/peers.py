"""The peer detectors tagsight is compared with (tests use them as oracles, benchmarks as peers), set up
safely. Needs the dev extras (pupil-apriltags).

pupil-apriltags (1.0.4) destroys a Detector's tag families *before* the detector, and
`apriltag_detector_destroy` then writes into the freed families (`quick_decode_uninit`): a heap
corruption that valgrind shows and that crashed our test suite at random, later, inside unrelated
numpy calls. `apriltag_detector()` returns a Detector whose destructor runs in the right order.
"""

from __future__ import annotations

__all__ = ["apriltag_detector"]


def _safe_del(self) -> None:
    ptr = getattr(self, "tag_detector_ptr", None)
    if ptr is None:
        return
    self.tag_detector_ptr = None
    # The detector first (it unregisters the families, touching them), then the families.
    self.libc.apriltag_detector_destroy.restype = None
    self.libc.apriltag_detector_destroy(ptr)
    for family, tf in self.tag_families.items():
        destroy = getattr(self.libc, f"{family}_destroy")
        destroy.restype = None
        destroy(tf)


def apriltag_detector(**kwargs):
    """A pupil_apriltags.Detector(**kwargs) with a destructor that does not corrupt the heap."""
    import pupil_apriltags

    if pupil_apriltags.Detector.__del__ is not _safe_del:
        pupil_apriltags.Detector.__del__ = _safe_del
    return pupil_apriltags.Detector(**kwargs)

"""tagsight — planar-marker augmented reality.

Find square fiducial tags (the course "AR tag") in images and video, estimate each tag's homography and
the camera's pose, and draw on the scene: an image warped onto the tag, a virtual cube standing on it.

Conventions (kept everywhere):

* image coordinates: x right, y down, origin at the centre of the top-left pixel (OpenCV's);
* tag corners: TL, TR, BR, BL of the upright tag;
* world frame (the handout's): origin at the tag's top-left corner, x towards its top-right corner,
  y towards its bottom-left corner, z into the tag (away from the camera); a cube of side s standing
  on the tag has its top face at z = -s;
* arrays are float64 unless the caller passes float32 for speed.
"""

from ._core import AMBIGUITY_LLR, DegenerateError, __version__
from .geometry import *  # noqa: F401,F403
from .geometry import __all__ as _geometry_all
from .detect import *  # noqa: F401,F403
from .detect import __all__ as _detect_all
from .render import *  # noqa: F401,F403
from .render import __all__ as _render_all
from .ar import *  # noqa: F401,F403
from .ar import __all__ as _ar_all

__all__ = ["AMBIGUITY_LLR", "DegenerateError", "__version__", *_geometry_all, *_detect_all, *_render_all, *_ar_all]

"""CPU reference stereo renderer: pinhole cameras, ray casting (thesis Eqs. 2.1-2.2), stereo, overlays.

>>> from echoguide.render import Camera, render_stereo, anaglyph, ultrasound_transfer
>>> cam = Camera.for_volume(volume)                        # probe face up, whole volume in view
>>> pair = render_stereo(volume, cam, transfer=ultrasound_transfer(), early_termination=True)
>>> rgb = anaglyph(pair.left, pair.right)                  # uint8 (H, W, 3)
"""

from echoguide.render.camera import Camera, project, rays
from echoguide.render.overlay import Overlays, OverlayStyle, draw_overlays
from echoguide.render.raycast import (BACKENDS, DEFAULT_EARLY_TERMINATION, Rendering, classify, piecewise_transfer,
                                      render, ultrasound_transfer)
from echoguide.render.stereo import (STEREO_MODES, StereoRendering, anaglyph, compose, render_stereo,
                                     side_by_side, stereo_angle_rad, stereo_cameras, to_rgb, to_uint8,
                                     top_bottom)

__all__ = ["Camera", "rays", "project", "Rendering", "render", "classify", "ultrasound_transfer", "piecewise_transfer", "BACKENDS",
           "DEFAULT_EARLY_TERMINATION", "StereoRendering", "stereo_cameras", "stereo_angle_rad", "render_stereo",
           "to_uint8", "to_rgb", "side_by_side", "top_bottom", "anaglyph", "compose", "STEREO_MODES",
           "Overlays", "OverlayStyle", "draw_overlays"]

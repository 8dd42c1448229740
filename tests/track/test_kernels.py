"""compile_kernels reaches every kernel signature the trackers use, so none compiles in a real-time run.

A kernel compiling on a tracked volume holds the GIL for seconds: the demo lost poses for ~2 s and
a robot link in the same process reported its peer silent. Here the trackers follow the beating
heart (the live demo's scene, 12 volumes, tracking after the first) after ``compile_kernels`` and
no kernel of ``_radon_kernels`` or ``_search_kernels`` may gain a signature.
"""

from __future__ import annotations

import numba

from echoguide.sim.rigs import servo_heart_rig
from echoguide.track import InstrumentModel, InstrumentTracker
from echoguide.track import _radon_kernels, _search_kernels
from echoguide.track.kernels import compile_kernels
from echoguide.track.target import TargetTracker


def _signatures() -> dict[str, set[str]]:
    out = {}
    for module in (_radon_kernels, _search_kernels):
        for name, f in vars(module).items():
            if isinstance(f, numba.core.registry.CPUDispatcher):
                out[f"{module.__name__}.{name}"] = {str(s) for s in f.signatures}
    return out


def test_no_kernel_compiles_after_compile_kernels_while_tracking_the_heart():
    rig = servo_heart_rig(bpm=60.0, seed=3)
    rig.hold(rig.placement_for_wrist(rig.wrist0_mm, 0.0))
    itrack = InstrumentTracker(InstrumentModel.from_instrument(rig.scene.instrument))
    ttrack = TargetTracker()
    compile_kernels()
    before = _signatures()
    found = 0
    for n in range(12):
        volume = rig.scene.simulate(0.04 * n, n).volume
        pose = itrack.update(volume)
        ttrack.update(volume, exclude=pose)
        found += pose is not None and pose.found
    new = {k: v - before.get(k, set()) for k, v in _signatures().items() if v - before.get(k, set())}
    assert found >= 10  # the tracking paths (a region around the last pose) were reached
    assert not new, f"compiled while tracking: {new}"

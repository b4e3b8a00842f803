"""The live viewer and offscreen video of a run.

Both draw, as the method's Fig. 3 does, the closest segment of each inter-arm
capsule pair.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..errors import DependencyError, InputError

if TYPE_CHECKING:
    import mujoco

__all__ = ["VideoWriter", "Viewer"]

_GL_HELP = (
    "offscreen rendering needs an OpenGL backend: set MUJOCO_GL=egl (Debian/Ubuntu: `apt-get install libegl1`) "
    "or MUJOCO_GL=osmesa (`apt-get install libosmesa6`)"
)


def _add_segments(scene: mujoco.MjvScene, segments: Sequence[np.ndarray], max_len: float = 0.15) -> None:
    """Draw each closest segment (a, b) (6,) [m] shorter than ``max_len`` as a white line."""
    import mujoco

    for seg in segments:
        if scene.ngeom >= scene.maxgeom:
            break
        a, b = seg[:3], seg[3:]
        if np.linalg.norm(b - a) > max_len:  # only pairs close enough to matter
            continue
        g = scene.geoms[scene.ngeom]
        mujoco.mjv_initGeom(
            g,
            mujoco.mjtGeom.mjGEOM_LINE,
            np.zeros(3),
            np.zeros(3),
            np.zeros(9),
            np.array([1.0, 1.0, 1.0, 1.0], dtype=np.float32),
        )
        mujoco.mjv_connector(g, mujoco.mjtGeom.mjGEOM_LINE, 2.0, a, b)
        scene.ngeom += 1


class VideoWriter:
    """Renders frames offscreen at ``fps`` and writes an animated GIF (``.gif``) when closed."""

    def __init__(
        self, model: mujoco.MjModel, path: str | Path, fps: float = 30.0, size: tuple[int, int] = (480, 640)
    ) -> None:
        self.path = Path(path)
        if self.path.suffix.lower() != ".gif":
            raise InputError(f"--video writes an animated GIF; give a file ending in .gif, not {self.path.name}")
        os.environ.setdefault("MUJOCO_GL", "egl")
        import mujoco

        try:
            self.renderer = mujoco.Renderer(model, size[0], size[1])
        # What mujoco raises without a usable GL backend: ImportError (the backend's library is
        # missing), RuntimeError (a context that cannot be created or made current), OSError (a
        # library that does not load) and FatalError (MuJoCo's own GL check).
        except (ImportError, RuntimeError, OSError, mujoco.FatalError) as exc:
            raise DependencyError(f"{_GL_HELP} (MUJOCO_GL={os.environ.get('MUJOCO_GL')}: {exc})") from None
        self.camera = mujoco.MjvCamera()
        self.camera.lookat[:] = [0.4, 0.0, 1.1]
        self.camera.distance, self.camera.azimuth, self.camera.elevation = 2.6, 150.0, -25.0
        self.period, self.next_t, self.frames = 1.0 / fps, 0.0, []

    def __call__(self, model: mujoco.MjModel, data: mujoco.MjData, t: float, segments: Sequence[np.ndarray]) -> None:
        """Hook of the simulation at each distance sample (``t`` [s])."""
        if t + 1e-9 < self.next_t:
            return
        self.next_t += self.period
        self.renderer.update_scene(data, self.camera)
        _add_segments(self.renderer.scene, segments)
        self.frames.append(self.renderer.render().copy())

    def close(self) -> Path:
        """Write the GIF; returns its path."""
        from PIL import Image

        if not self.frames:
            raise InputError("no frames were rendered; run the simulation before closing the video")
        images = [Image.fromarray(f) for f in self.frames]
        images[0].save(self.path, save_all=True, append_images=images[1:], duration=int(1000 * self.period), loop=0)
        return self.path


class Viewer:
    """MuJoCo's passive viewer, synced at every distance sample, with the closest segments drawn."""

    def __init__(self) -> None:
        if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
            raise DependencyError(
                "--viewer needs a display (DISPLAY is not set); use --video FILE.gif to render offscreen"
            )
        self.handle = None

    def __call__(self, model: mujoco.MjModel, data: mujoco.MjData, t: float, segments: Sequence[np.ndarray]) -> None:
        """Hook of the simulation at each distance sample (``t`` [s])."""
        if self.handle is None:  # opened on the simulation's own model and data
            import mujoco.viewer

            self.handle = mujoco.viewer.launch_passive(model, data)
        with self.handle.lock():
            self.handle.user_scn.ngeom = 0
            _add_segments(self.handle.user_scn, segments)
        self.handle.sync()

    def close(self) -> None:
        """Close the window."""
        if self.handle is not None:
            self.handle.close()

"""Fast, exact RGB-D rendering of a MuJoCo scene from any camera pose (one renderer per env, reused every step).

Why not gymnasium's ``render``: it renders with the scene file's costly settings (Adroit asks for a 3024x1680
buffer, 8x MSAA, shadows) and returns a non-linear z-buffer instead of metres. This module builds on
``mujoco.Renderer`` (for its GL context and scene) but renders each view with **one** ``mjr_render`` and reads RGB
and depth together, then converts the reversed-Z buffer to metric z-depth exactly as ``mujoco.Renderer`` does.

Transparent geoms (e.g. the Adroit pen, alpha 0.6, and its target, alpha 0.3) write no depth in a normal pass, so
for scenes that contain visible transparent geoms a second, depth-only pass renders them opaque.

Poses are camera-to-world 4x4 in the OpenCV frame (see ``common/camera_geometry.py``). Any pose can be rendered:
the GL camera of the scene is overwritten with it after ``mjv_updateScene``, so the image and the returned
matrices always agree.
"""

from __future__ import annotations

import atexit
import math
import weakref

import mujoco
import numpy as np

from common.camera_geometry import intrinsics_from_fovy, mujoco_camera_to_world

_OPEN_RENDERERS: weakref.WeakSet = weakref.WeakSet()
_exit_hook_registered = False


def _close_open_renderers() -> None:
    """Free the GL contexts still open at interpreter exit, before EGL's own exit hook terminates the display
    (otherwise every leftover context prints an ``EGL_NOT_INITIALIZED`` traceback from ``__del__``)."""
    for renderer in list(_OPEN_RENDERERS):
        try:
            renderer.close()
        except Exception:  # pragma: no cover - best effort at exit
            pass


def _track(renderer: MujocoRGBDRenderer) -> None:
    # atexit runs hooks last-in first-out and EGL registers eglTerminate when its first context is made, so ours
    # is registered after that (here, after a context exists) to run before it.
    global _exit_hook_registered
    _OPEN_RENDERERS.add(renderer)
    if not _exit_hook_registered:
        atexit.register(_close_open_renderers)
        _exit_hook_registered = True


class MujocoRGBDRenderer:
    """RGB (uint8 ``[H, W, 3]``) and metric z-depth (float32 ``[H, W]``, 0 = no geometry) of a MuJoCo model.

    Args:
        model: the ``MjModel`` to render. Its offscreen buffer is resized to the image size and MSAA is turned
            off (``model.vis.quality.offsamples = 0``) before the GL context is created.
        height, width: image size in pixels.
        shadows, reflections: MuJoCo's ``mjRND_SHADOW`` / ``mjRND_REFLECTION`` (off by default: they cost 3-10x
            and are not needed for learning).
        opaque_depth: render transparent geoms opaque in a depth-only pass so they get depth (only done when the
            scene has visible transparent geoms).
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        height: int,
        width: int,
        shadows: bool = False,
        reflections: bool = False,
        opaque_depth: bool = True,
    ) -> None:
        if height <= 0 or width <= 0:
            raise ValueError(f"image size must be positive, got (H, W) = ({height}, {width})")
        self.model = model
        self.height, self.width = int(height), int(width)
        model.vis.global_.offwidth = self.width
        model.vis.global_.offheight = self.height
        model.vis.quality.offsamples = 0
        self._renderer = mujoco.Renderer(model, self.height, self.width)
        flags = self._renderer.scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SHADOW] = bool(shadows)
        flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = bool(reflections)
        self._option = mujoco.MjvOption()
        self._camera = mujoco.MjvCamera()
        self._rgb = np.empty((self.height, self.width, 3), dtype=np.uint8)
        self._zbuf = np.empty((self.height, self.width), dtype=np.float32)
        extent = model.stat.extent
        self.znear = float(model.vis.map.znear * extent)
        self.zfar = float(model.vis.map.zfar * extent)
        self._transparent = self._visible_transparent_geoms() if opaque_depth else np.zeros(0, dtype=np.int64)
        _track(self)

    # ------------------------------------------------------------------ helpers
    def _visible_transparent_geoms(self) -> np.ndarray:
        """Ids of geoms that are drawn (group enabled, alpha > 0) but partly transparent (alpha < 1)."""
        m = self.model
        alpha = m.geom_rgba[:, 3].copy()
        has_mat = m.geom_matid >= 0
        alpha[has_mat] = np.where(
            (m.geom_rgba[has_mat] == np.array([0.5, 0.5, 0.5, 1.0], dtype=np.float32)).all(-1),
            m.mat_rgba[m.geom_matid[has_mat], 3],  # default geom rgba: the material's colour is used
            alpha[has_mat],
        )
        visible = np.asarray(self._option.geomgroup, dtype=bool)[np.clip(m.geom_group, 0, 5)]
        return np.flatnonzero(visible & (alpha > 0) & (alpha < 1))

    def named_camera_id(self, name: str) -> int:
        """Id of a camera in the scene XML; ``KeyError`` listing the valid names otherwise."""
        cam_id = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, name)
        if cam_id < 0:
            raise KeyError(f"unknown camera {name!r}; cameras in this scene: {self.camera_names()}")
        return int(cam_id)

    def camera_names(self) -> list[str]:
        return [self.model.camera(i).name for i in range(self.model.ncam)]

    def camera_pose(self, data: mujoco.MjData, cam_id: int) -> np.ndarray:
        """Camera-to-world 4x4 (OpenCV) of scene camera ``cam_id`` in the current state."""
        return mujoco_camera_to_world(data.cam_xpos[cam_id], data.cam_xmat[cam_id])

    def intrinsics(self, fovy_deg: float) -> np.ndarray:
        return intrinsics_from_fovy(fovy_deg, self.height, self.width)

    def _depth_from_zbuffer(self, zbuf: np.ndarray) -> np.ndarray:
        """Reversed-Z buffer (1 at near, 0 at far, rows bottom-up) -> metric z-depth, top-down, 0 for background."""
        z = np.flipud(zbuf).astype(np.float64)
        near, far = self.znear, self.zfar
        depth = near * far / (near + z * (far - near))
        depth[z <= 0.0] = 0.0  # cleared buffer: nothing was drawn (or beyond the far plane)
        return depth.astype(np.float32)

    # ------------------------------------------------------------------ rendering
    def update_scene(self, data: mujoco.MjData, cam_id: int | None, pose: np.ndarray | None, fovy: float) -> None:
        """Build the scene for scene camera ``cam_id`` (or a free camera), then force ``pose`` / ``fovy`` into it."""
        cam = self._camera
        if cam_id is None:
            cam.type = mujoco.mjtCamera.mjCAMERA_FREE
            mujoco.mjv_defaultFreeCamera(self.model, cam)
        else:
            cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
            cam.fixedcamid = cam_id
        self._renderer.update_scene(data, cam, self._option)
        if pose is None:
            return
        pose = np.asarray(pose, dtype=np.float64)
        half = self.znear * math.tan(math.radians(fovy) / 2.0)
        for gl_cam in self._renderer.scene.camera:  # both stereo eyes (identical without stereo)
            gl_cam.pos[:] = pose[:3, 3]
            gl_cam.forward[:] = pose[:3, 2]  # OpenCV +z looks forward
            gl_cam.up[:] = -pose[:3, 1]  # OpenCV +y points down
            gl_cam.frustum_center = 0.0
            gl_cam.frustum_width = 0.0  # 0: width follows the viewport's aspect ratio (square pixels)
            gl_cam.frustum_bottom = -half
            gl_cam.frustum_top = half
            gl_cam.frustum_near = self.znear
            gl_cam.frustum_far = self.zfar

    def render_current(self) -> tuple[np.ndarray, np.ndarray]:
        """Render the scene built by :meth:`update_scene`: ``(rgb [H, W, 3] uint8, depth [H, W] float32)``."""
        r = self._renderer
        if r._mjr_context is None:
            raise RuntimeError("render called after close()")
        if r._gl_context is not None:
            r._gl_context.make_current()
        mujoco.mjr_render(r._rect, r.scene, r._mjr_context)
        mujoco.mjr_readPixels(self._rgb, self._zbuf, r._rect, r._mjr_context)
        rgb = np.flipud(self._rgb).copy()
        if self._transparent.size:
            self._opaque_depth_pass()
        return rgb, self._depth_from_zbuffer(self._zbuf)

    def _opaque_depth_pass(self) -> None:
        """Re-render depth with the scene's transparent geoms made opaque (RGB of the first pass is kept)."""
        r = self._renderer
        scene = r.scene
        changed = []
        for i in range(scene.ngeom):
            g = scene.geoms[i]
            if g.objtype == mujoco.mjtObj.mjOBJ_GEOM and g.objid in self._transparent_set:
                changed.append((g, float(g.rgba[3])))
                g.rgba[3] = 1.0
        mujoco.mjr_render(r._rect, scene, r._mjr_context)
        mujoco.mjr_readPixels(None, self._zbuf, r._rect, r._mjr_context)
        for g, a in changed:
            g.rgba[3] = a

    @property
    def _transparent_set(self) -> set[int]:
        if not hasattr(self, "_tset"):
            self._tset = set(int(i) for i in self._transparent)
        return self._tset

    def render(
        self, data: mujoco.MjData, cam_id: int | None = None, pose: np.ndarray | None = None, fovy: float | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Render one view. ``pose=None`` uses scene camera ``cam_id`` as it is; ``fovy=None`` its own fovy."""
        if fovy is None:
            fovy = float(self.model.cam_fovy[cam_id]) if cam_id is not None else float(self.model.vis.global_.fovy)
        if cam_id is None and pose is None:
            raise ValueError("a free camera (cam_id=None) needs an explicit pose")
        if pose is None and fovy != float(self.model.cam_fovy[cam_id]):
            pose = self.camera_pose(data, cam_id)
        self.update_scene(data, cam_id, pose, fovy)
        return self.render_current()

    def segmentation(self, data: mujoco.MjData, cam_id: int | None = None, pose=None, fovy=None) -> np.ndarray:
        """Per-pixel ``(object id, object type)`` int32 ``[H, W, 2]`` (-1 for background); for tests and masks."""
        if fovy is None:
            fovy = float(self.model.cam_fovy[cam_id]) if cam_id is not None else float(self.model.vis.global_.fovy)
        if pose is None and cam_id is not None:
            pose = self.camera_pose(data, cam_id)
        self.update_scene(data, cam_id, pose, fovy)
        self._renderer.enable_segmentation_rendering()
        try:
            return self._renderer.render()
        finally:
            self._renderer.disable_segmentation_rendering()

    def close(self) -> None:
        """Free the GL context now (avoids EGL errors at interpreter exit)."""
        if getattr(self, "_renderer", None) is not None:
            self._renderer.close()
            self._renderer = None

    def __del__(self):  # pragma: no cover - best effort
        try:
            self.close()
        except Exception:
            pass

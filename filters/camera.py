"""Camera intrinsics and lens distortion, with analytic Jacobians.

The projection is a chain, one Jacobian per link (as in OpenVINS):

    p_c (3)  --pinhole-->  m = (x/z, y/z) (2)  --distort-->  m_d (2)  --K-->  uv (2)

``m`` is the ideal (undistorted) normalised image point, ``m_d`` the distorted one and
``uv`` pixels, origin at the centre of the top-left pixel. Every function is vectorised
over N points: inputs ``(N, 3)`` or ``(N, 2)``, Jacobians ``(N, 2, 3)`` / ``(N, 2, 2)``.

Distortion models (``CameraModel.distortion_model``):

- ``none``: pinhole.
- ``radtan``: OpenCV radial-tangential, coefficients (k1, k2, p1, p2[, k3]).
- ``equidistant``: OpenCV fisheye / Kannala-Brandt, coefficients (k1, k2, k3, k4).
- ``davison``: Davison's one-parameter radial model (SceneLib, MonoSLAM 2007 sec. 3.5):
  r_d = r_u / sqrt(1 + 2 k1 r_u^2), radius in pixels; coefficients (k1,).
- ``civera``: the two-parameter radial model of Civera/Montiel's MATLAB code, defined by
  its undistortion u_u - c = (u_d - c)(1 + K1 r_d^2 + K2 r_d^4) with r_d in millimetres
  on the sensor (pixel size dx, dy); coefficients (K1, K2, dx_mm, dy_mm).

Undistortion of the models without a closed form runs Newton's method on ``distort``; the
Jacobian of undistortion is the inverse of the distortion Jacobian (implicit function
theorem), so it needs no model-specific derivation.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .configuration import ConfigError

DISTORTION_MODELS = ("none", "radtan", "equidistant", "davison", "civera")
_N_COEFFS = {"none": (0,), "radtan": (4, 5), "equidistant": (4,), "davison": (1,), "civera": (4,)}


@dataclass(frozen=True)
class CameraModel:
    """Intrinsics of one camera: image size in pixels, focal lengths and principal point in
    pixels, and a distortion model with its coefficients (see the module docstring)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion_model: str = "none"
    distortion: tuple[float, ...] = field(default=())
    rolling_shutter_readout_s: float = 0.0
    """Time from the first row's exposure to one row after the last's, s (a datasheet
    property of the sensor; 0: global shutter). Row r is exposed at
    t_frame + (r - (height - 1) / 2) * readout / height: a frame's timestamp is when its
    centre line was exposed."""

    def __post_init__(self) -> None:
        readout = float(self.rolling_shutter_readout_s)
        if not (np.isfinite(readout) and readout >= 0.0):
            raise ConfigError(f"camera.rolling_shutter_readout_s: must be >= 0 s, got {readout}")
        object.__setattr__(self, "rolling_shutter_readout_s", readout)
        if self.width <= 0 or self.height <= 0:
            raise ConfigError(f"camera: image size {self.width}x{self.height} must be positive")
        if not (self.fx > 0 and self.fy > 0):
            raise ConfigError(f"camera: fx, fy must be positive, got {self.fx}, {self.fy}")
        if self.distortion_model not in DISTORTION_MODELS:
            raise ConfigError(
                f"camera.distortion_model: {self.distortion_model!r} is not one of "
                f"{list(DISTORTION_MODELS)}"
            )
        object.__setattr__(self, "distortion", tuple(float(c) for c in self.distortion))
        if len(self.distortion) not in _N_COEFFS[self.distortion_model]:
            raise ConfigError(
                f"camera.distortion: model {self.distortion_model} takes "
                f"{_N_COEFFS[self.distortion_model]} coefficients, got {len(self.distortion)}"
            )
        if self.distortion_model == "radtan" and not any(self.distortion):
            object.__setattr__(self, "distortion_model", "none")
            object.__setattr__(self, "distortion", ())

    # ---------------------------------------------------------------- construction
    @property
    def K(self) -> np.ndarray:
        """3x3 intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def focal_px(self) -> float:
        """Geometric mean of fx and fy, px: converts a pixel error to an angle (rad)."""
        return float(np.sqrt(self.fx * self.fy))

    @property
    def has_distortion(self) -> bool:
        return self.distortion_model != "none"

    @property
    def rolling_shutter(self) -> bool:
        """True when the camera declares a readout time (rows exposed one after another)."""
        return self.rolling_shutter_readout_s > 0.0

    def scaled(self, factor: float) -> CameraModel:
        """The same camera for an image resized by ``factor`` (pixel-domain coefficients of
        the ``davison`` and ``civera`` models are scaled accordingly)."""
        coeffs = self.distortion
        if self.distortion_model == "davison":
            coeffs = (coeffs[0] / factor**2,)
        elif self.distortion_model == "civera":
            coeffs = (coeffs[0], coeffs[1], coeffs[2] / factor, coeffs[3] / factor)
        return CameraModel(
            width=round(self.width * factor),
            height=round(self.height * factor),
            fx=self.fx * factor,
            fy=self.fy * factor,
            cx=(self.cx + 0.5) * factor - 0.5,
            cy=(self.cy + 0.5) * factor - 0.5,
            distortion_model=self.distortion_model,
            distortion=coeffs,
            rolling_shutter_readout_s=self.rolling_shutter_readout_s,
        )

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any]) -> CameraModel:
        """Parse either monoslam's ``camera.yaml`` (keys width height fx fy cx cy and
        optionally ``distortion`` [list], ``distortion_model``, or Civera's K1 K2 dx_mm
        dy_mm, and ``rolling_shutter_readout_s``: absent, 0, a global shutter) or an
        OpenCV calibration file (camera_matrix, distortion_coefficients, image_width,
        image_height, optional distortion_model) already parsed to a dict."""
        try:
            if "camera_matrix" in data:
                return cls._from_opencv(data)
            return cls._from_monoslam(data)
        except KeyError as exc:
            raise ConfigError(f"camera: missing key {exc.args[0]!r}") from exc
        except (TypeError, ValueError) as exc:
            if isinstance(exc, ConfigError):
                raise
            raise ConfigError(f"camera: {exc}") from exc

    @classmethod
    def _from_monoslam(cls, d: Mapping[str, Any]) -> CameraModel:
        known = {
            "width", "height", "fx", "fy", "cx", "cy", "distortion", "distortion_model",
            "K1", "K2", "dx_mm", "dy_mm", "depth_scale", "name", "rolling_shutter_readout_s",
        }
        unknown = sorted(set(d) - known)
        if unknown:
            raise ConfigError(f"camera.{unknown[0]}: unknown key; allowed {sorted(known)}")
        model = str(d.get("distortion_model", "")).lower()
        coeffs: tuple[float, ...]
        if "K1" in d:
            model = "civera"
            coeffs = (float(d["K1"]), float(d.get("K2", 0.0)),
                      float(d["dx_mm"]), float(d["dy_mm"]))
        elif model == "civera":
            coeffs = tuple(float(c) for c in d["distortion"])  # as to_mapping() writes
        else:
            raw = d.get("distortion", ())
            if isinstance(raw, (int, float)):
                raw = [raw]
            coeffs = tuple(float(c) for c in raw)
            if not model:
                model = "radtan" if coeffs else "none"
            if model in ("radtan", "plumb_bob") and len(coeffs) > 5:
                coeffs = coeffs[:5]
            if model == "plumb_bob":
                model = "radtan"
            if model == "fisheye":
                model = "equidistant"
            if model == "none":
                coeffs = ()
        return cls(
            width=int(d["width"]), height=int(d["height"]),
            fx=float(d["fx"]), fy=float(d["fy"]), cx=float(d["cx"]), cy=float(d["cy"]),
            distortion_model=model, distortion=coeffs,
            rolling_shutter_readout_s=float(d.get("rolling_shutter_readout_s", 0.0)),
        )

    @classmethod
    def _from_opencv(cls, d: Mapping[str, Any]) -> CameraModel:
        def matrix(entry: Any) -> np.ndarray:
            if isinstance(entry, Mapping):
                return np.asarray(entry["data"], dtype=np.float64)
            return np.asarray(entry, dtype=np.float64).ravel()

        K = matrix(d["camera_matrix"]).reshape(3, 3)
        coeffs = tuple(matrix(d.get("distortion_coefficients", {"data": []})).tolist())
        model = str(d.get("distortion_model", "radtan")).lower()
        model = {"plumb_bob": "radtan", "fisheye": "equidistant"}.get(model, model)
        if model == "radtan":
            coeffs = coeffs[:5]
            if len(coeffs) not in (4, 5):
                coeffs = (coeffs + (0.0,) * 5)[:5]
        return cls(
            width=int(d["image_width"]), height=int(d["image_height"]),
            fx=float(K[0, 0]), fy=float(K[1, 1]), cx=float(K[0, 2]), cy=float(K[1, 2]),
            distortion_model=model, distortion=coeffs,
        )

    def to_mapping(self) -> dict[str, Any]:
        """The ``camera.yaml`` form of this camera (the readout only for a rolling shutter,
        so a global-shutter camera's file is as it always was)."""
        out: dict[str, Any] = {
            "width": self.width, "height": self.height,
            "fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy,
            "distortion_model": self.distortion_model, "distortion": list(self.distortion),
        }
        if self.rolling_shutter:
            out["rolling_shutter_readout_s"] = self.rolling_shutter_readout_s
        return out

    # ---------------------------------------------------------------- distortion link
    def distort(self, m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distort ideal normalised points.

        Args:
            m: (N, 2) ideal normalised coordinates (x/z, y/z).
        Returns:
            m_d: (N, 2) distorted normalised coordinates,
            dmd_dm: (N, 2, 2) Jacobian of m_d with respect to m.
        """
        m = np.asarray(m, dtype=np.float64).reshape(-1, 2)
        n = m.shape[0]
        x, y = m[:, 0], m[:, 1]
        J = np.zeros((n, 2, 2))
        model, c = self.distortion_model, self.distortion
        if model == "none":
            J[:, 0, 0] = 1.0
            J[:, 1, 1] = 1.0
            return m.copy(), J
        if model == "radtan":
            k1, k2, p1, p2 = c[:4]
            k3 = c[4] if len(c) > 4 else 0.0
            r2 = x * x + y * y
            radial = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
            dradial_dr2 = k1 + 2 * k2 * r2 + 3 * k3 * r2**2
            xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
            yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
            J[:, 0, 0] = radial + x * dradial_dr2 * 2 * x + 2 * p1 * y + p2 * 6 * x
            J[:, 0, 1] = x * dradial_dr2 * 2 * y + 2 * p1 * x + p2 * 2 * y
            J[:, 1, 0] = y * dradial_dr2 * 2 * x + p1 * 2 * x + 2 * p2 * y
            J[:, 1, 1] = radial + y * dradial_dr2 * 2 * y + p1 * 6 * y + 2 * p2 * x
            return np.stack([xd, yd], axis=1), J
        if model == "equidistant":
            k1, k2, k3, k4 = c
            r = np.sqrt(x * x + y * y)
            theta = np.arctan(r)
            t2 = theta * theta
            theta_d = theta * (1 + k1 * t2 + k2 * t2**2 + k3 * t2**3 + k4 * t2**4)
            dthetad_dtheta = 1 + 3 * k1 * t2 + 5 * k2 * t2**2 + 7 * k3 * t2**3 + 9 * k4 * t2**4
            small = r < 1e-9
            r_safe = np.where(small, 1.0, r)
            s = np.where(small, 1.0, theta_d / r_safe)  # scale m_d = s * m
            # ds/dr = (dthetad/dr * r - theta_d) / r^2, dthetad/dr = dthetad/dtheta / (1+r^2)
            ds_dr = np.where(
                small, 0.0,
                (dthetad_dtheta / (1 + r_safe**2) * r_safe - theta_d) / r_safe**2,
            )
            dr_dx = np.where(small, 0.0, x / r_safe)
            dr_dy = np.where(small, 0.0, y / r_safe)
            J[:, 0, 0] = s + x * ds_dr * dr_dx
            J[:, 0, 1] = x * ds_dr * dr_dy
            J[:, 1, 0] = y * ds_dr * dr_dx
            J[:, 1, 1] = s + y * ds_dr * dr_dy
            return m * s[:, None], J
        if model == "davison":
            (k1,) = c
            # radius in pixels: r_u^2 = (fx x)^2 + (fy y)^2
            r2 = (self.fx * x) ** 2 + (self.fy * y) ** 2
            g = 1.0 / np.sqrt(1 + 2 * k1 * r2)
            dg_dr2 = -k1 * g**3
            dr2_dx = 2 * self.fx**2 * x
            dr2_dy = 2 * self.fy**2 * y
            J[:, 0, 0] = g + x * dg_dr2 * dr2_dx
            J[:, 0, 1] = x * dg_dr2 * dr2_dy
            J[:, 1, 0] = y * dg_dr2 * dr2_dx
            J[:, 1, 1] = g + y * dg_dr2 * dr2_dy
            return m * g[:, None], J
        # civera: defined by its undistortion; distort by Newton on that map.
        md = self._newton_invert(m, self._undistort_civera)
        _, dm_dmd = self._undistort_civera(md)
        return md, np.linalg.inv(dm_dmd)

    def _undistort_civera(self, md: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Civera's undistortion m = m_d (1 + K1 r_d^2 + K2 r_d^4) and its Jacobian d m/d m_d.
        r_d is in millimetres: r_d^2 = (dx fx x_d)^2 + (dy fy y_d)^2."""
        K1, K2, dx, dy = self.distortion
        sx, sy = dx * self.fx, dy * self.fy
        xd, yd = md[:, 0], md[:, 1]
        r2 = (sx * xd) ** 2 + (sy * yd) ** 2
        f = 1 + K1 * r2 + K2 * r2**2
        df_dr2 = K1 + 2 * K2 * r2
        J = np.empty((md.shape[0], 2, 2))
        J[:, 0, 0] = f + xd * df_dr2 * 2 * sx**2 * xd
        J[:, 0, 1] = xd * df_dr2 * 2 * sy**2 * yd
        J[:, 1, 0] = yd * df_dr2 * 2 * sx**2 * xd
        J[:, 1, 1] = f + yd * df_dr2 * 2 * sy**2 * yd
        return md * f[:, None], J

    @staticmethod
    def _newton_invert(
        target: np.ndarray, fn: Any, iterations: int = 20
    ) -> np.ndarray:
        """Solve fn(z) = target for z (vectorised 2-d Newton), starting at z = target."""
        z = target.copy()
        for _ in range(iterations):
            val, J = fn(z)
            r = val - target
            if np.all(np.abs(r) < 1e-13):
                break
            z = z - np.linalg.solve(J, r[:, :, None])[:, :, 0]
        return np.asarray(z)

    def undistort_normalised(self, md: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Inverse of :meth:`distort`: (N, 2) distorted -> (N, 2) ideal normalised points,
        with the Jacobian d m / d m_d, (N, 2, 2)."""
        md = np.asarray(md, dtype=np.float64).reshape(-1, 2)
        if self.distortion_model == "none":
            J = np.zeros((md.shape[0], 2, 2))
            J[:, 0, 0] = J[:, 1, 1] = 1.0
            return md.copy(), J
        if self.distortion_model == "civera":
            return self._undistort_civera(md)
        m = self._newton_invert(md, self.distort)
        _, dmd_dm = self.distort(m)
        return m, np.linalg.inv(dmd_dm)

    # ---------------------------------------------------------------- full chain
    def project(self, p_c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project camera-frame points to pixels.

        Args:
            p_c: (N, 3) points in the camera frame (z forward, metres or any unit).
        Returns:
            uv: (N, 2) pixels, duv_dpc: (N, 2, 3) Jacobian. Points with z <= 0 give
            meaningless values; callers check ``p_c[:, 2] > 0`` themselves.
        """
        p_c = np.asarray(p_c, dtype=np.float64).reshape(-1, 3)
        z = p_c[:, 2]
        inv_z = 1.0 / np.where(np.abs(z) < 1e-12, 1e-12, z)
        m = p_c[:, :2] * inv_z[:, None]
        md, dmd_dm = self.distort(m)
        uv = np.empty_like(md)
        uv[:, 0] = self.fx * md[:, 0] + self.cx
        uv[:, 1] = self.fy * md[:, 1] + self.cy
        # diag(fx, fy) dmd_dm dm_dp, with dm_dp = [[1/z, 0, -x/z^2], [0, 1/z, -y/z^2]],
        # written out: a stacked product of 2x2 and 2x3 matrices costs several times more
        duv_dm = dmd_dm * np.array([self.fx, self.fy])[None, :, None]
        duv_dp = np.empty((p_c.shape[0], 2, 3))
        duv_dp[:, :, 0] = duv_dm[:, :, 0] * inv_z[:, None]
        duv_dp[:, :, 1] = duv_dm[:, :, 1] * inv_z[:, None]
        duv_dp[:, :, 2] = (duv_dm[:, :, 0] * (-m[:, 0] * inv_z)[:, None]
                           + duv_dm[:, :, 1] * (-m[:, 1] * inv_z)[:, None])
        return uv, duv_dp

    def unproject(self, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Back-project pixels to rays in the camera frame.

        Args:
            uv: (N, 2) pixels.
        Returns:
            rays: (N, 3) undistorted rays (x, y, 1), not normalised,
            dray_duv: (N, 3, 2) Jacobian of the ray with respect to the pixel.
        """
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        md = np.empty_like(uv)
        md[:, 0] = (uv[:, 0] - self.cx) / self.fx
        md[:, 1] = (uv[:, 1] - self.cy) / self.fy
        m, dm_dmd = self.undistort_normalised(md)
        rays = np.concatenate([m, np.ones((m.shape[0], 1))], axis=1)
        dmd_duv = np.array([[1.0 / self.fx, 0.0], [0.0, 1.0 / self.fy]])
        J = np.zeros((uv.shape[0], 3, 2))
        J[:, :2, :] = dm_dmd @ dmd_duv
        return rays, J

    def in_image(self, uv: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """(N,) bool: pixel inside the image with ``margin`` pixels to spare."""
        uv = np.asarray(uv).reshape(-1, 2)
        return (
            (uv[:, 0] >= margin) & (uv[:, 0] <= self.width - 1 - margin)
            & (uv[:, 1] >= margin) & (uv[:, 1] <= self.height - 1 - margin)
        )

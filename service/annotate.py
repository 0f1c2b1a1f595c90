"""The annotated camera image the service publishes (``<prefix>/<camera>/annotated``) and
the left half of ``monoslam run --video``, in the look of Davison's MonoSLAM and the ENSTA
videos, drawn with OpenCV only (a few milliseconds per frame).

Per feature of the :class:`~monoslam.filters.estimate.Estimate`:

- the predicted pixel and its **3-sigma** innovation ellipse from ``FeatureReport.S``
  (Mahalanobis distance 3, i.e. chi2(2) = 9, 98.9 %; ``n_sigma`` changes it; the gate of
  Civera et al. 2010, chi2(2) 95 %, is ``n_sigma = 2.45``);
- the measured pixel joined to the prediction by a line;
- a colour for the search outcome: green matched (an inlier of the update), red searched
  but not matched (a measurement rejected as an outlier is also marked with an x), blue
  predicted in view but not searched (no ellipse, e.g. too large);
- a marker for the parametrisation: circle for inverse-depth, square for XYZ;
- the feature id;

and a status line (frame, tracking state, features in the state / measured, ms per frame).
The drawing primitives (fixed-point coordinates, ellipses, colours) are shared with the
map's top view (``monoslam.tools.io.visualize``).
"""

from __future__ import annotations

from types import MappingProxyType

import cv2
import numpy as np
from monoslam.filters.estimate import Estimate, FeatureReport, TrackingState

# BGR colours
GREEN = (0, 200, 0)
RED = (0, 0, 255)
BLUE = (255, 96, 0)
GREY = (160, 160, 160)
WHITE = (255, 255, 255)
YELLOW = (0, 220, 255)
CYAN = (255, 255, 0)
ORANGE = (0, 140, 255)
PANEL_BG = (32, 32, 32)
STATE_COLOURS = MappingProxyType({
    TrackingState.TRACKING: GREEN,
    TrackingState.INITIALISING: YELLOW,
    TrackingState.LOST: RED,
})

# cv2.ellipse / cv2.circle take fixed-point coordinates with this many fractional bits
SHIFT = 3
ONE = 1 << SHIFT
MAX_PX = 1 << 14  # coordinates beyond this are clipped (cv2 needs int32 after the shift)
FONT = cv2.FONT_HERSHEY_SIMPLEX


def feature_status(f: FeatureReport) -> str:
    """The search outcome of one feature in this frame: ``matched``, ``rejected``
    (measured, but not accepted by the update), ``missed`` (searched, no match),
    ``not_searched`` (predicted in view without a search ellipse) or ``not_predicted``."""
    if f.matched:
        return "matched"
    if f.uv_measured is not None:
        return "rejected"
    if f.S is not None and f.searched:
        return "missed"
    if f.uv_predicted is not None:
        return "not_searched"
    return "not_predicted"


def status_colour(status: str) -> tuple[int, int, int]:
    """BGR colour of a :func:`feature_status` value."""
    if status == "matched":
        return GREEN
    if status in ("rejected", "missed"):
        return RED
    if status == "not_searched":
        return BLUE
    return GREY


def ellipse_axes(cov_2x2: np.ndarray, n_sigma: float
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Half-axes and orientation of the ``n_sigma`` ellipses of 2x2 covariances
    (closed-form eigen-decomposition; negative eigenvalues are clipped to 0).

    Args:
        cov_2x2: (..., 2, 2) symmetric covariances.
        n_sigma: Mahalanobis radius.
    Returns:
        major (...), minor (...): half-axis lengths in the covariance's units;
        angle_deg (...): angle of the major axis from the first axis towards the second.
    """
    cov = np.asarray(cov_2x2, dtype=np.float64)
    a, c = cov[..., 0, 0], cov[..., 1, 1]
    b = 0.5 * (cov[..., 0, 1] + cov[..., 1, 0])
    with np.errstate(invalid="ignore"):  # non-finite inputs give NaN, skipped by callers
        mean = 0.5 * (a + c)
        radius = np.hypot(0.5 * (a - c), b)
        major = n_sigma * np.sqrt(np.maximum(mean + radius, 0.0))
        minor = n_sigma * np.sqrt(np.maximum(mean - radius, 0.0))
        angle = 0.5 * np.degrees(np.arctan2(2.0 * b, a - c))
    return major, minor, angle


def fixed_point(x: float, y: float) -> tuple[int, int]:
    """Float pixel -> fixed-point int pixel for the cv2 ``shift`` argument (clipped)."""
    x = min(max(x, -MAX_PX), MAX_PX)
    y = min(max(y, -MAX_PX), MAX_PX)
    return round(x * ONE), round(y * ONE)


def draw_ellipses(img: np.ndarray, centres_px: np.ndarray, covs: np.ndarray,
                   n_sigma: float, colours: list[tuple[int, int, int]],
                   px_per_unit: float = 1.0) -> None:
    """Draw the ``n_sigma`` ellipses of ``covs`` (N, 2, 2), given in image axes (y down),
    around ``centres_px`` (N, 2), scaled by ``px_per_unit``. Non-finite ones are skipped."""
    if len(centres_px) == 0:
        return
    major, minor, angle = ellipse_axes(covs, n_sigma)
    limit = float(MAX_PX)
    major_px = np.minimum(major * px_per_unit, limit)
    minor_px = np.minimum(minor * px_per_unit, limit)
    ok = (np.isfinite(major_px) & np.isfinite(minor_px) & np.isfinite(angle)
          & np.all(np.isfinite(centres_px), axis=1))
    for i in np.nonzero(ok)[0].tolist():
        cv2.ellipse(img, fixed_point(float(centres_px[i, 0]), float(centres_px[i, 1])),
                    (round(float(major_px[i]) * ONE), round(float(minor_px[i]) * ONE)),
                    float(angle[i]), 0.0, 360.0, colours[i], 1, cv2.LINE_AA, SHIFT)


def draw_marker(img: np.ndarray, u: float, v: float, parametrisation: str,
                 colour: tuple[int, int, int], size: float = 3.0) -> None:
    """Circle for inverse-depth, square for XYZ features."""
    if parametrisation == "xyz":
        cv2.rectangle(img, fixed_point(u - size, v - size), fixed_point(u + size, v + size),
                      colour, 1, cv2.LINE_AA, SHIFT)
    else:
        cv2.circle(img, fixed_point(u, v), round(size * ONE), colour, 1, cv2.LINE_AA, SHIFT)


def _frame_ms(estimate: Estimate) -> float | None:
    timing = estimate.timing_ms
    if not timing:
        return None
    if "total" in timing:
        return float(timing["total"])
    return float(sum(timing.values()))


def _status_text(estimate: Estimate) -> str:
    ms = _frame_ms(estimate)
    parts = [
        f"#{estimate.frame_index}",
        f"t={estimate.timestamp:.2f}s",
        str(estimate.state.value),
        f"feat {estimate.n_features_in_state}",
        f"meas {estimate.n_measured}",
    ]
    if ms is not None:
        parts.append(f"{ms:.1f} ms")
    if estimate.multiview_start:
        parts.append("MULTI-VIEW START")
    elif estimate.reinitialised:
        parts.append("REINIT")
    return "  ".join(parts)


def draw_image_annotations(
    image_bgr: np.ndarray, estimate: Estimate, n_sigma: float = 3.0, show_ids: bool = True
) -> None:
    """Draw features and the status line onto ``image_bgr`` (H, W, 3) uint8, in place."""
    shown = [f for f in estimate.features
             if f.uv_predicted is not None and np.all(np.isfinite(f.uv_predicted))]
    colours = [status_colour(feature_status(f)) for f in shown]
    with_s = [i for i, f in enumerate(shown) if f.S is not None]
    if with_s:
        draw_ellipses(image_bgr,
                       np.array([shown[i].uv_predicted for i in with_s], dtype=np.float64),
                       np.array([shown[i].S for i in with_s], dtype=np.float64),
                       n_sigma, [colours[i] for i in with_s])
    for f, colour in zip(shown, colours):
        assert f.uv_predicted is not None
        u, v = float(f.uv_predicted[0]), float(f.uv_predicted[1])
        draw_marker(image_bgr, u, v, f.parametrisation, colour)
        if f.uv_measured is not None and np.all(np.isfinite(f.uv_measured)):
            zu, zv = float(f.uv_measured[0]), float(f.uv_measured[1])
            cv2.line(image_bgr, fixed_point(u, v), fixed_point(zu, zv), colour, 1, cv2.LINE_AA,
                     SHIFT)
            if f.matched:
                cv2.circle(image_bgr, fixed_point(zu, zv), round(1.5 * ONE), colour, -1,
                           cv2.LINE_AA, SHIFT)
            else:  # measured, rejected by the update: an x
                d = 3.0
                cv2.line(image_bgr, fixed_point(zu - d, zv - d), fixed_point(zu + d, zv + d),
                         colour, 1, cv2.LINE_AA, SHIFT)
                cv2.line(image_bgr, fixed_point(zu + d, zv - d), fixed_point(zu - d, zv + d),
                         colour, 1, cv2.LINE_AA, SHIFT)
        if show_ids:
            cv2.putText(image_bgr, str(f.feature_id), (round(u) + 5, round(v) - 5), FONT, 0.33,
                        colour, 1, cv2.LINE_AA)
    cv2.rectangle(image_bgr, (0, 0), (image_bgr.shape[1] - 1, 17), (0, 0, 0), -1)
    cv2.putText(image_bgr, _status_text(estimate), (4, 13), FONT, 0.42,
                STATE_COLOURS.get(estimate.state, WHITE), 1, cv2.LINE_AA)

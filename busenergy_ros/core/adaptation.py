"""Online adaptation of mass and rolling resistance from the measured DC power (paper section 6).

The paper's outlook: with the vehicle's velocity and energy data available online, adapt the
model's parameters while it runs. The passenger load (mass) and the rolling resistance are the
two parameters of its Table 1 that vary most from trip to trip; both enter the wheel force
linearly, so a recursive least-squares (RLS) estimator with exponential forgetting tracks them.

Measured wheel force. On a driving sample (``P_DC > 5 kW``, ``V > 3 m/s``) the declared
powertrain is inverted: the powertrain share ``P_pt = P_DC - aux_power_w`` satisfies
``P_pt = P_wheel + P_loss(omega, T)`` with ``omega = V G / r`` and ``T = P_wheel / omega``; a few
Newton steps on ``P_wheel + P_loss(omega, P_wheel / omega) - P_pt = 0`` solve it (a plain
fixed-point iteration contracts too slowly at high torque, where the copper loss is steep).
Constant-efficiency mode: ``P_wheel = P_pt * drive_efficiency``. Samples whose motor torque
lies outside the loss map's grid or above the torque-limit curve are not used.
``F_meas = P_wheel / V``.

Regression. With the (known) aerodynamic force removed,

    y = F_meas - 1/2 rho C_d A_f (V + w)|V + w|
      = m (k a + g sin alpha) + (m f_r) g cos alpha = phi^T theta,
    theta = [m, m f_r],   phi = [k a + g sin alpha, g cos alpha]

(``k`` = rotating-mass factor). RLS with forgetting factor lambda, written as a Kalman update
so that ``P`` is a covariance in physical units:

    P- = P / lambda,  S = phi^T P- phi + R,  K = P- phi / S,
    theta += K (y - phi^T theta),  P = P- - K phi^T P-

``R`` (residual variance) is an exponentially weighted mean of the squared a-priori residuals
minus their predicted share, floored; the reported standard deviations are ``sqrt(diag P)``
(``f_r`` by the delta method). Forgetting is suspended while the covariance is above its prior
(no wind-up on long stretches without excitation, e.g. cruising on the flat).

Safeguards: a sample whose a-priori residual exceeds 5 sqrt(S) is an outlier (counted, not
used); the estimate is clamped to ``m`` in ``[0.7 m_declared, m_declared + max_payload_kg]`` and
``f_r`` in ``[0.5, 2.0] f_r,declared``. Everything per sample is plain Python arithmetic.
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from busenergy_ros.core.model import VehicleModel
from busenergy_ros.core.powertrain import torque_limit_scalar_nm

FloatArray = npt.NDArray[np.float64]

MIN_DRIVE_POWER_W = 5000.0
MIN_SPEED_MPS = 3.0
OUTLIER_SIGMA = 5.0
MASS_LOWER_FACTOR = 0.7
FR_BOUNDS_FACTOR = (0.5, 2.0)
INITIAL_FR_STD_SHARE = 0.25
INITIAL_NOISE_STD_N = 1500.0
MIN_NOISE_STD_N = 50.0
NOISE_AVERAGING = 0.01
NEWTON_ITERATIONS = 6
WARMUP_SAMPLES = 20


class OnlineAdapter:
    """RLS estimate of mass and rolling resistance (see module docstring).

    Args:
        model: The declared model (mass, f_r, powertrain, aero).
        max_payload_kg: Upper bound on the load above the declared mass [kg].
        forgetting_factor: lambda per used sample (1.0 = no forgetting).
        initial_mass_std_kg: Prior standard deviation of the mass [kg].
        estimate_rolling_resistance: Estimate f_r too (the node's adaptation). False: f_r
            stays at the declared value and only the mass is estimated (``theta_1 = f_r
            theta_0`` with a rank-one covariance, so every update keeps it): the tracker of a
            ``mass`` effect, where f_r is not the effect -- free, the intercept takes the
            regression dilution of the acceleration's slope and the mass comes out low
            (doc/diagnose.md).
    """

    def __init__(self, model: VehicleModel, max_payload_kg: float = 6000.0,
                 forgetting_factor: float = 0.999, initial_mass_std_kg: float = 3000.0,
                 estimate_rolling_resistance: bool = True) -> None:
        self.declared = model
        self.forgetting_factor = forgetting_factor
        self.initial_mass_std_kg = initial_mass_std_kg
        self.estimate_rolling_resistance = estimate_rolling_resistance
        self.mass_bounds_kg = (MASS_LOWER_FACTOR * model.mass_kg,
                               model.mass_kg + max_payload_kg)
        fr = model.rolling_resistance_coefficient
        # Without f_r estimation its bounds are the declared value: the sanity clamp of every
        # update then keeps theta_1 = f_r theta_0 exactly (not only to rounding).
        self.fr_bounds = ((FR_BOUNDS_FACTOR[0] * fr, FR_BOUNDS_FACTOR[1] * fr)
                          if estimate_rolling_resistance else (fr, fr))
        self._ratio = model.gear_ratio / model.wheel_radius_m
        self._aero_k = 0.5 * model.drag_coefficient * model.frontal_area_m2
        lm = model.loss_map
        self._map_w = ((float(lm.speeds_rad_s[0]), float(lm.speeds_rad_s[-1]))
                       if lm is not None else (0.0, math.inf))
        self._map_t_max = float(lm.torques_nm[-1]) if lm is not None else math.inf
        self.reset()

    def reset(self) -> None:
        """Back to the declared parameters and the prior covariance."""
        m = self.declared.mass_kg
        fr = self.declared.rolling_resistance_coefficient
        self._th0 = m
        self._th1 = m * fr
        var_m = self.initial_mass_std_kg ** 2
        var_fr = (INITIAL_FR_STD_SHARE * fr) ** 2 if self.estimate_rolling_resistance else 0.0
        # theta_1 = m f_r: var = f_r^2 var_m + m^2 var_fr, covariance f_r var_m.
        self._p00 = var_m
        self._p01 = fr * var_m
        self._p11 = fr * fr * var_m + m * m * var_fr
        self._trace0 = self._p00 + self._p11
        self._prior = (self._p00, self._p11)
        self._r = INITIAL_NOISE_STD_N ** 2
        self.samples_used = 0
        self.samples_rejected = 0
        self.outliers = 0
        self.last_residual_n = 0.0

    # ---- estimates ---------------------------------------------------------------------
    @property
    def mass_kg(self) -> float:
        """Estimated mass [kg]."""
        return self._th0

    @property
    def mass_std_kg(self) -> float:
        """Standard deviation of the mass estimate [kg]."""
        return math.sqrt(max(self._p00, 0.0))

    @property
    def rolling_resistance(self) -> float:
        """Estimated rolling resistance coefficient f_r [-]."""
        return self._th1 / self._th0

    @property
    def rolling_resistance_std(self) -> float:
        """Standard deviation of f_r (delta method on theta_1 / theta_0) [-]."""
        m, c = self._th0, self._th1
        var = (self._p11 / (m * m) + (c * c) * self._p00 / m ** 4
               - 2.0 * c * self._p01 / m ** 3)
        return math.sqrt(max(var, 0.0))

    @property
    def noise_std_n(self) -> float:
        """Current residual standard deviation of the wheel-force regression [N]."""
        return math.sqrt(self._r)

    def adapted_model(self) -> VehicleModel:
        """The declared model with the adapted mass and rolling resistance."""
        return self.declared.with_changes(mass_kg=self._th0,
                                          rolling_resistance_coefficient=self.rolling_resistance)

    def model_at_sigma(self, n_sigma: float) -> VehicleModel:
        """Adapted model with mass and f_r both moved by ``n_sigma`` standard deviations."""
        m = min(max(self._th0 + n_sigma * self.mass_std_kg, 1.0), 1.0e6)
        fr = min(max(self.rolling_resistance + n_sigma * self.rolling_resistance_std, 1e-5), 0.2)
        return self.declared.with_changes(mass_kg=m, rolling_resistance_coefficient=fr)

    # ---- measurement -------------------------------------------------------------------
    def measured_wheel_force_n(self, v_mps: float, measured_power_w: float,
                               aux_power_w: float | None = None) -> float | None:
        """Wheel force [N] from a driving DC-power sample, None when the sample is unusable.

        ``aux_power_w`` [W] replaces the declared aux load (e.g. one tracked online).
        """
        model = self.declared
        if not (measured_power_w > MIN_DRIVE_POWER_W and v_mps > MIN_SPEED_MPS):
            return None
        # The model divides the powertrain's DC power by drive_efficiency_scale (a powertrain
        # that lost efficiency draws more); the inverse multiplies it back before the loss map.
        p_pt = ((measured_power_w - (model.aux_power_w if aux_power_w is None else aux_power_w))
                * model.drive_efficiency_scale)
        if p_pt <= 0.0:
            return None
        omega = v_mps * self._ratio
        t_lim = torque_limit_scalar_nm(omega, model.max_motor_torque_nm, model.max_motor_power_w)
        loss_map = model.loss_map
        if loss_map is None:
            p_wheel = p_pt * model.drive_efficiency
        else:
            if omega > self._map_w[1] or omega < self._map_w[0]:
                return None
            # Newton on g(P_w) = P_w + loss(omega, P_w / omega) - P_pt (the loss is bilinear in
            # torque inside a grid cell, so this converges in two or three steps).
            p_wheel = p_pt * 0.9
            for _ in range(NEWTON_ITERATIONS):
                torque = p_wheel / omega
                if torque > self._map_t_max or torque <= 0.0:
                    return None
                loss = loss_map.loss_scalar(omega, torque)
                slope = (loss_map.loss_scalar(omega, torque + 1.0) - loss) / omega
                step = (p_wheel + loss - p_pt) / (1.0 + slope)
                p_wheel -= step
                if -1.0 < step < 1.0:
                    break
            if p_wheel <= 0.0:
                return None
        torque = p_wheel / omega
        if torque > t_lim * 1.02 or torque > self._map_t_max:
            return None
        return p_wheel / v_mps

    def measured_wheel_forces_n(self, v_mps: npt.ArrayLike,
                                measured_power_w: npt.ArrayLike) -> FloatArray:
        """Vectorised twin of :meth:`measured_wheel_force_n` (declared aux load): NaN where
        that gives None. The same arithmetic element by element, so the same numbers."""
        model = self.declared
        v = np.asarray(v_mps, dtype=np.float64)
        p = np.asarray(measured_power_w, dtype=np.float64)
        out = np.full(v.shape, np.nan)
        with np.errstate(invalid='ignore', divide='ignore'):
            p_pt = (p - model.aux_power_w) * model.drive_efficiency_scale
            ok = (p > MIN_DRIVE_POWER_W) & (v > MIN_SPEED_MPS) & (p_pt > 0.0)
            rows = np.flatnonzero(ok)
            vv, pp = v[rows], p_pt[rows]
            omega = vv * self._ratio
            t_lim = np.minimum(model.max_motor_power_w / omega, model.max_motor_torque_nm)
            loss_map = model.loss_map
            if loss_map is None:
                p_wheel = pp * model.drive_efficiency
                good = np.ones(len(rows), dtype=bool)
            else:
                good = ~((omega > self._map_w[1]) | (omega < self._map_w[0]))
                p_wheel = pp * 0.9
                active = good.copy()
                for _ in range(NEWTON_ITERATIONS):
                    k = np.flatnonzero(active)
                    if k.size == 0:
                        break
                    w_k = omega[k]
                    pw_k = p_wheel[k]
                    torque = pw_k / w_k
                    bad = (torque > self._map_t_max) | (torque <= 0.0)
                    good[k[bad]] = False
                    active[k[bad]] = False
                    keep = ~bad
                    k, w_k, pw_k, torque = k[keep], w_k[keep], pw_k[keep], torque[keep]
                    loss = loss_map.loss(w_k, torque)
                    slope = (loss_map.loss(w_k, torque + 1.0) - loss) / w_k
                    step = (pw_k + loss - pp[k]) / (1.0 + slope)
                    p_wheel[k] = pw_k - step
                    active[k[(step > -1.0) & (step < 1.0)]] = False
                good &= p_wheel > 0.0
            torque = p_wheel / omega
            good &= ~((torque > t_lim * 1.02) | (torque > self._map_t_max))
            out[rows[good]] = p_wheel[good] / vv[good]
        return out

    def update_with_force(self, v: float, a: float, grade: float, rho: float, force: float,
                          headwind_mps: float | None = None) -> bool:
        """The regression step of :meth:`update` for a measured wheel force [N] already
        worked out (:meth:`measured_wheel_force_n`; ``headwind_mps`` None: declared)."""
        model = self.declared
        wind = model.headwind_mps if headwind_mps is None else headwind_mps
        g = model.gravity_mps2
        inv = 1.0 / math.sqrt(1.0 + grade * grade)
        sin_a, cos_a = grade * inv, inv
        rel = v + wind
        y = force - self._aero_k * rho * rel * abs(rel)
        phi0 = model.rotating_mass_factor * a + g * sin_a
        phi1 = g * cos_a
        lam = self.forgetting_factor
        if self._p00 + self._p11 > self._trace0 or self._p00 > self._prior[0]:
            lam = 1.0
        p00, p01, p11 = self._p00 / lam, self._p01 / lam, self._p11 / lam
        pp0 = p00 * phi0 + p01 * phi1
        pp1 = p01 * phi0 + p11 * phi1
        s_pred = phi0 * pp0 + phi1 * pp1
        s = s_pred + self._r
        e = y - (phi0 * self._th0 + phi1 * self._th1)
        self.last_residual_n = e
        if self.samples_used >= WARMUP_SAMPLES and e * e > (OUTLIER_SIGMA ** 2) * s:
            self.outliers += 1
            self.samples_rejected += 1
            # A persistent level shift must not lock the filter out: let R grow slowly.
            self._r += NOISE_AVERAGING * (e * e / (OUTLIER_SIGMA ** 2) - self._r)
            return False
        k0, k1 = pp0 / s, pp1 / s
        th0 = self._th0 + k0 * e
        th1 = self._th1 + k1 * e
        self._p00 = p00 - k0 * pp0
        self._p01 = p01 - k0 * pp1
        self._p11 = p11 - k1 * pp1
        # Residual variance: EW mean of e^2 minus the parameter share, floored.
        r_new = e * e - s_pred
        floor = MIN_NOISE_STD_N ** 2
        self._r += NOISE_AVERAGING * ((r_new if r_new > floor else floor) - self._r)
        # Sanity bounds.
        lo_m, hi_m = self.mass_bounds_kg
        th0 = lo_m if th0 < lo_m else (hi_m if th0 > hi_m else th0)
        fr = th1 / th0
        lo_f, hi_f = self.fr_bounds
        fr = lo_f if fr < lo_f else (hi_f if fr > hi_f else fr)
        self._th0 = th0
        self._th1 = fr * th0
        self.samples_used += 1
        return True

    def regression_rows(self, v: FloatArray, a: FloatArray, grade: FloatArray, rho: FloatArray,
                        force: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """The regressors and targets ``(phi0, phi1, y)`` of :meth:`update_with_force` for many
        samples at once (the same arithmetic, element by element; declared headwind).

        For :meth:`update_many` (the batch replay).
        """
        model = self.declared
        g = model.gravity_mps2
        inv = np.sqrt(1.0 + grade * grade)
        np.divide(1.0, inv, out=inv)
        rel = v + model.headwind_mps
        y = force - self._aero_k * rho * rel * np.abs(rel)
        phi0 = model.rotating_mass_factor * a + g * (grade * inv)
        phi1 = g * inv
        return phi0, phi1, y

    def update_many(self, phi0: Sequence[float], phi1: Sequence[float], y: Sequence[float],
                    start: int, stop: int) -> None:
        """:meth:`update_with_force` on rows ``start .. stop - 1`` of :meth:`regression_rows`, in
        order (NaN ``y``: a rejected sample, as a NaN measured force is); the same arithmetic
        and state, with the state in local variables."""
        lam0 = self.forgetting_factor
        trace0, prior0 = self._trace0, self._prior[0]
        p00, p01, p11 = self._p00, self._p01, self._p11
        th0, th1, r_noise = self._th0, self._th1, self._r
        used, rejected, outliers = self.samples_used, self.samples_rejected, self.outliers
        last = self.last_residual_n
        lo_m, hi_m = self.mass_bounds_kg
        lo_f, hi_f = self.fr_bounds
        gate = OUTLIER_SIGMA ** 2
        floor = MIN_NOISE_STD_N ** 2
        avg = NOISE_AVERAGING
        for k in range(start, stop):
            yk = y[k]
            if yk != yk:  # NaN: no measured force
                rejected += 1
                continue
            f0, f1 = phi0[k], phi1[k]
            lam = 1.0 if (p00 + p11 > trace0 or p00 > prior0) else lam0
            q00, q01, q11 = p00 / lam, p01 / lam, p11 / lam
            pp0 = q00 * f0 + q01 * f1
            pp1 = q01 * f0 + q11 * f1
            s_pred = f0 * pp0 + f1 * pp1
            s = s_pred + r_noise
            e = yk - (f0 * th0 + f1 * th1)
            last = e
            if used >= WARMUP_SAMPLES and e * e > gate * s:
                outliers += 1
                rejected += 1
                r_noise += avg * (e * e / gate - r_noise)
                continue
            k0, k1 = pp0 / s, pp1 / s
            t0 = th0 + k0 * e
            t1 = th1 + k1 * e
            p00 = q00 - k0 * pp0
            p01 = q01 - k0 * pp1
            p11 = q11 - k1 * pp1
            r_new = e * e - s_pred
            r_noise += avg * ((r_new if r_new > floor else floor) - r_noise)
            t0 = lo_m if t0 < lo_m else (hi_m if t0 > hi_m else t0)
            fr = t1 / t0
            fr = lo_f if fr < lo_f else (hi_f if fr > hi_f else fr)
            th0 = t0
            th1 = fr * t0
            used += 1
        self._p00, self._p01, self._p11 = p00, p01, p11
        self._th0, self._th1, self._r = th0, th1, r_noise
        self.samples_used, self.samples_rejected, self.outliers = used, rejected, outliers
        self.last_residual_n = last

    def open_doors(self, std_kg: float) -> None:
        """The load may have changed (a stop): add ``std_kg`` [kg] of mass uncertainty.

        The added mass ``d`` also moves ``theta_1 = m f_r`` by ``d f_r``, so the covariance
        grows by ``std_kg^2 [1, f_r; f_r, f_r^2]``.
        """
        var = std_kg * std_kg
        fr = self.rolling_resistance
        self._p00 += var
        self._p01 += fr * var
        self._p11 += fr * fr * var

    def update(self, v: float, a: float, grade: float, rho: float,
               measured_power_w: float, model: VehicleModel | None = None) -> bool:
        """Use one sample (speed [m/s], accel [m/s^2], grade, rho [kg/m^3], DC power [W]).

        ``model``: the model predicting now (its aux load and headwind, e.g. tracked online,
        replace the declared ones); None = the declared model.

        Returns:
            True if the sample updated the estimate; False on regen, standstill, low power,
            torque outside the map, non-finite input or an outlier.
        """
        if not (math.isfinite(v) and math.isfinite(a) and math.isfinite(grade)
                and math.isfinite(rho) and math.isfinite(measured_power_w)):
            self.samples_rejected += 1
            return False
        aux = None if model is None else model.aux_power_w
        force = self.measured_wheel_force_n(v, measured_power_w, aux)
        if force is None:
            self.samples_rejected += 1
            return False
        return self.update_with_force(v, a, grade, rho, force,
                                      None if model is None else model.headwind_mps)

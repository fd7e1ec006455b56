"""Factor-graph smoother math: the graph, iSAM2 per scan, the final smoothed path and map. No I/O.

The baseline a SLAM user would compare a particle filter with (docs/architecture.md, "The smoother
baseline"). One ``Pose2`` per scan (key ``x``: 0 the start pose, k + 1 scan k), one ``Point2`` per
landmark (key ``l``). Between consecutive poses an odometry factor integrated from the recorded
noisy controls with the pose filter's motion model (``kernels.predict_with_covariance``), its
covariance propagated to first order from the filter's control noise; per observation a
range-bearing factor with the filter's R, made robust (Huber, ``HUBER_K``) for sources without a
simulator, whose outliers the noise model does not describe. iSAM2 (QR factorisation) gives the online estimate of
each pose right after its own update; at the end the final iSAM2 estimate (``isam2``) or a batch
Levenberg-Marquardt fit initialised from it (``batch``) gives the smoothed path and map.

A sensor mounted off the pose (offset M, ahead and left, facing the heading) is modelled exactly by
making the pose variables the sensor's, s = x M: the odometry becomes M⁻¹ Δ M with the covariance
Ad(M⁻¹) Σ Ad(M⁻¹)ᵀ, the range-bearing factors are then direct, and the vehicle poses x = s M⁻¹
(covariance Ad(M) Σs Ad(M)ᵀ) are what the smoother returns.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import gtsam
import numpy as np

from swarmslam.common import fmath as fm
from swarmslam.common import kernels as K
from swarmslam.common.config import FilterConfig, Scenario
from swarmslam.common.models import (
    MotionModel,
    calibrate_controls,
    control_calibration,
    inv2,
    inverse_observe,
    mahalanobis2,
    observe_jacobians,
    wrap,
)

ISAM2, BATCH = "isam2", "batch"
FINALS = (ISAM2, BATCH)

START_SIGMA = (1e-6, 1e-6, 1e-6)  # the prior on the start pose (m, m, rad): the filters start there exactly
# added to each odometry covariance's diagonal (m², m², rad²): an interval without noise (a robot
# standing still under per-time noise) would otherwise give a singular factor
ODOMETRY_FLOOR = 1e-10
BATCH_MAX_ITERATIONS = 100
# the Huber threshold of the robust range-bearing factors, in σ of the whitened residual: quadratic
# within 1.345 σ, linear beyond; 95 % efficient when the residuals are Gaussian
HUBER_K = 1.345

NEW, REJECTED = -1, -2  # nearest-neighbour association: an observation that starts a landmark, or is dropped


def pose_key(k: int) -> int:
    """The graph key of pose ``k`` (0: the start, k + 1: scan k)."""
    return gtsam.symbol("x", k)


def landmark_key(i: int) -> int:
    """The graph key of landmark ``i`` (a source's id, or the smoother's own label under ml association)."""
    return gtsam.symbol("l", i)


def _rot(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


def frame_jacobian(theta: float) -> np.ndarray:
    """(3, 3): a pose perturbation in world axes (dx, dy, dθ) from one in body axes at heading ``theta``."""
    a = np.eye(3)
    a[:2, :2] = _rot(theta)
    return a


def to_body(cov: np.ndarray, theta: float) -> np.ndarray:
    """A pose covariance in world axes as one in the body axes of heading ``theta`` (GTSAM's tangent space)."""
    a = frame_jacobian(-theta)
    return fm.matmul(fm.matmul(a, cov), a.T)


def to_world(cov: np.ndarray, theta: float) -> np.ndarray:
    """The inverse of :func:`to_body`."""
    a = frame_jacobian(theta)
    return fm.matmul(fm.matmul(a, cov), a.T)


@dataclass
class Odometry:
    """The controls of one interval between poses, integrated: the relative pose in the frame of
    the interval's first pose, and its covariance there (world-axis convention, x y θ)."""

    motion: MotionModel
    pose: np.ndarray = field(default_factory=lambda: np.zeros((1, 3)))
    cov: np.ndarray = field(default_factory=lambda: np.zeros((1, 3, 3)))

    def add(self, u0: float, u1: float, q: np.ndarray, dt: float) -> None:
        """Move by one control with noise covariance ``q`` (2, 2): Pv ← Gv Pv Gvᵀ + Gu Q Guᵀ."""
        m = self.motion
        self.pose, self.cov = K.predict_with_covariance(
            self.pose, self.cov, u0, u1, q, m.code, m.wheelbase, dt, m.encoder_offset
        )

    def relative(self) -> gtsam.Pose2:
        x, y, th = self.pose[0].tolist()
        return gtsam.Pose2(x, y, th)

    def factor_covariance(self) -> np.ndarray:
        """The covariance of the BetweenFactor's error: the integrated covariance in the body axes of the
        interval's last pose (GTSAM's right perturbation, first order), with the floor on its diagonal."""
        c = to_body(self.cov[0], float(self.pose[0, 2]))
        c = 0.5 * (c + c.T)
        return c + ODOMETRY_FLOOR * np.eye(3)


@dataclass
class ScanUpdate:
    """What one scan did: the online pose estimate (x, y, θ) with its marginal covariance in world
    axes, and per observation the landmark it went to (its id or label; NEW/REJECTED under ml)."""

    pose: np.ndarray
    cov: np.ndarray
    assoc: np.ndarray
    new: int
    factors: int


@dataclass
class Final:
    """The smoothed estimate: a pose (x, y, θ) per scan, the landmarks (ids, means), and the batch fit."""

    path: np.ndarray
    ids: np.ndarray
    means: np.ndarray
    chi2: float
    dof: int
    iterations: int


class Smoother:
    """Poses per scan and landmarks in one factor graph, updated by iSAM2 at every scan.

    ``huber``: the Huber threshold (σ) of the range-bearing factors, or None for Gaussian ones.
    ``sensor_offset``: the sensor's mount (ahead, left; m) in the vehicle frame, or None at the pose.
    """

    def __init__(
        self,
        fcfg: FilterConfig,
        scenario: Scenario,
        start_pose: np.ndarray,
        motion: MotionModel,
        final: str = ISAM2,
        association: str = "known",
        huber: float | None = None,
        sensor_offset: np.ndarray | None = None,
    ) -> None:
        if final not in FINALS:
            raise ValueError(f"unknown smoother final estimate {final!r}: use one of {', '.join(FINALS)}")
        self.final_kind = final
        self.motion = motion
        self.q = scenario.q_filter()
        self.q_rate = scenario.q_rate()
        self.u_cal = control_calibration(scenario.speed_scale, scenario.turn_scale, scenario.steer_offset_deg)
        self.r = scenario.r_filter()
        # GTSAM's bearing-range measurement is (bearing, range): R reordered
        r_br = np.array([[self.r[1, 1], self.r[1, 0]], [self.r[0, 1], self.r[0, 0]]])
        self.huber = huber
        self.r_noise = gtsam.noiseModel.Gaussian.Covariance(r_br)
        if huber is not None:  # a Huber loss on the whitened residual; the odometry stays Gaussian
            self.r_noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(huber), self.r_noise)
        self.ml = association == "ml"
        self.max_range = scenario.max_range
        self.assoc_d2 = -2.0 * math.log1p(-fcfg.association_probability)  # χ²₂ gate
        self.new_d2 = -2.0 * math.log1p(-fcfg.new_landmark_probability)
        params = gtsam.ISAM2Params()
        params.setFactorization("QR")  # Cholesky: IndeterminateSystemException on these odometry covariances
        self.isam = gtsam.ISAM2(params)
        self.graph = gtsam.NonlinearFactorGraph()  # every factor, for the batch fit and its χ²
        self.dims = 0  # measurement dimensions in ``graph``
        self.landmarks: list[int] = []  # in order of first sighting
        self.known: set[int] = set()
        # ml association: each landmark's iSAM2 marginal as of its last observation (see _associate)
        self.lm_cov: dict[int, np.ndarray] = {}
        self.next_label = 0
        self.scans = 0
        self.odo = Odometry(motion)
        # the sensor's mount M and the adjoints that move tangent vectors between vehicle and sensor
        self.mount: gtsam.Pose2 | None = None
        if sensor_offset is not None and np.any(np.asarray(sensor_offset) != 0.0):
            a, b = (float(v) for v in sensor_offset)
            self.mount = gtsam.Pose2(a, b, 0.0)
            self.mount_inv = self.mount.inverse()
            self.to_sensor = self.mount_inv.AdjointMap()
            self.to_vehicle = self.mount.AdjointMap()
        start = self._sensor(gtsam.Pose2(*np.asarray(start_pose, dtype=np.float64).tolist()))
        prior = gtsam.PriorFactorPose2(pose_key(0), start, gtsam.noiseModel.Diagonal.Sigmas(np.array(START_SIGMA)))
        values = gtsam.Values()
        values.insert(pose_key(0), start)
        self._new = gtsam.NonlinearFactorGraph()  # factors not yet given to iSAM2
        self._add(prior, 3)
        self.isam.update(self._new, values)
        self._new = gtsam.NonlinearFactorGraph()
        self.last = start  # the estimate of the latest pose (the sensor's when mounted)
        self.last_cov = np.zeros((3, 3))  # its marginal in world axes

    def _sensor(self, pose: gtsam.Pose2) -> gtsam.Pose2:
        """The sensor's pose on vehicle pose ``pose`` (the pose itself without a mount)."""
        return pose if self.mount is None else pose.compose(self.mount)

    def _vehicle(self, pose: gtsam.Pose2) -> gtsam.Pose2:
        """The vehicle's pose under sensor pose ``pose`` (the pose itself without a mount)."""
        return pose if self.mount is None else pose.compose(self.mount_inv)

    def _add(self, factor: gtsam.NonlinearFactor, dim: int) -> None:
        """A factor of ``dim`` measurement dimensions, for the next iSAM2 update and the whole graph."""
        self._new.add(factor)
        self.graph.add(factor)
        self.dims += dim

    # -- control step -------------------------------------------------------------------------
    def predict(self, u: np.ndarray, dt: float) -> None:
        """Integrate one control into the interval's odometry, with the pose filter's control noise:
        Q per step, or q_rate / dt while the command is non-zero (PoseFilter._control_noise)."""
        u = calibrate_controls(u, self.u_cal)
        if self.q_rate is None:
            q = self.q
        elif dt <= 0.0 or not np.any(u != 0.0):
            q = np.zeros((2, 2))
        else:
            q = self.q_rate / dt
        self.odo.add(float(u[0]), float(u[1]), q, float(dt))

    # -- scan ---------------------------------------------------------------------------------
    def update(self, ids: np.ndarray, z: np.ndarray) -> ScanUpdate:
        """Add pose k + 1 with its odometry factor and one range-bearing factor per observation
        ``z`` (n, 2: range, bearing) of landmark ``ids`` (n; ignored under ml association), then
        run one iSAM2 update; return the online estimate."""
        k = self.scans + 1
        xk = pose_key(k)
        rel = self.odo.relative()
        cov = self.odo.factor_covariance()
        if self.mount is not None:  # between sensor poses: M⁻¹ Δ M, its error moved by Ad(M⁻¹)
            rel = self.mount_inv.compose(rel).compose(self.mount)
            cov = fm.matmul(fm.matmul(self.to_sensor, cov - ODOMETRY_FLOOR * np.eye(3)), self.to_sensor.T)
            cov = 0.5 * (cov + cov.T) + ODOMETRY_FLOOR * np.eye(3)
        self._add(gtsam.BetweenFactorPose2(pose_key(k - 1), xk, rel, gtsam.noiseModel.Gaussian.Covariance(cov)), 3)
        guess = self.last.compose(rel)
        values = gtsam.Values()
        values.insert(xk, guess)
        pred_cov = self._predicted_cov(rel, cov, guess.theta()) if self.ml and len(z) else None
        labels = self._associate(guess, pred_cov, z) if self.ml else np.asarray(ids, dtype=np.int64)
        gpose = np.array([guess.x(), guess.y(), guess.theta()])
        new = 0
        for j, lab in enumerate(labels.tolist()):
            if lab == REJECTED:
                continue
            if lab == NEW:
                lab = self.next_label
                self.next_label += 1
                labels[j] = lab
            key = landmark_key(lab)
            if lab not in self.known:
                lm, _ = inverse_observe(gpose, z[j], self.r)
                values.insert(key, gtsam.Point2(float(lm[0]), float(lm[1])))
                self.known.add(lab)
                self.landmarks.append(lab)
                new += 1
            rng, brg = float(z[j, 0]), float(z[j, 1])
            self._add(gtsam.BearingRangeFactor2D(xk, key, gtsam.Rot2(brg), rng, self.r_noise), 2)
        self.isam.update(self._new, values)
        if self.ml:
            for lab in set(labels.tolist()) - {REJECTED}:
                self.lm_cov[lab] = self.isam.marginalCovariance(landmark_key(lab))
        factors = self._new.size()
        self._new = gtsam.NonlinearFactorGraph()
        self.last = self.isam.calculateEstimatePose2(xk)
        marginal = self.isam.marginalCovariance(xk)
        self.last_cov = to_world(marginal, self.last.theta())
        self.scans = k
        self.odo = Odometry(self.motion)
        vehicle, vcov = self.last, self.last_cov
        if self.mount is not None:
            vehicle = self._vehicle(self.last)
            vcov = to_world(fm.matmul(fm.matmul(self.to_vehicle, marginal), self.to_vehicle.T), vehicle.theta())
        pose = np.array([vehicle.x(), vehicle.y(), vehicle.theta()])
        return ScanUpdate(pose, 0.5 * (vcov + vcov.T), labels, new, factors)

    def _predicted_cov(self, rel: gtsam.Pose2, factor_cov: np.ndarray, heading: float) -> np.ndarray:
        """The world-axis covariance of the new (sensor) pose: the last pose's marginal moved by the
        odometry ``rel`` with its factor covariance ``factor_cov``, the new pose at ``heading``."""
        th = self.last.theta()
        t = fm.matvec(_rot(th), np.array([rel.x(), rel.y()]))
        g = np.eye(3)
        g[0, 2], g[1, 2] = -t[1], t[0]
        odo = to_world(self.odo.cov[0], th) if self.mount is None else to_world(factor_cov, heading)
        return fm.matmul(fm.matmul(g, self.last_cov), g.T) + odo

    def _associate(self, guess: gtsam.Pose2, pose_cov: np.ndarray | None, z: np.ndarray) -> np.ndarray:
        """Nearest neighbour with a χ² gate against the current estimate (sources without ids).

        Candidates are the landmarks within the sensor's range plus 3 m of the predicted pose. The
        innovation covariance is Hv P Hvᵀ + Hl Pl Hlᵀ + R with the predicted pose's covariance and each
        landmark's iSAM2 marginal as of its last observation (their correlation ignored): a marginal only
        shrinks as factors are added, so the older one is conservative, and recovering every candidate's
        at every scan dominated the cost (0.8 ms each, tens of candidates a scan on Victoria Park). Pairs within the gate of
        ``association_probability`` are taken greedily by ascending distance, each observation and
        landmark once; an observation left over is a new landmark beyond the gate of
        ``new_landmark_probability`` of every candidate, else rejected (the filters' rule).
        """
        n = len(z)
        out = np.full(n, NEW, dtype=np.int64)
        if n == 0 or not self.landmarks or pose_cov is None:
            return out
        est = self.isam.calculateEstimate()
        pose = np.array([guess.x(), guess.y(), guess.theta()])
        cands, means = [], []
        for lab in self.landmarks:
            p = est.atPoint2(landmark_key(lab))
            if math.hypot(p[0] - pose[0], p[1] - pose[1]) <= self.max_range + 3.0:
                cands.append(lab)
                means.append(p)
        if not cands:
            return out
        lm = np.array(means, dtype=np.float64)
        zp, hv, hl = observe_jacobians(np.broadcast_to(pose, (len(cands), 3)), lm)
        d2 = np.empty((n, len(cands)))
        for c, lab in enumerate(cands):
            pl = self.lm_cov[lab]
            s = fm.matmul(fm.matmul(hv[c], pose_cov), hv[c].T) + fm.matmul(fm.matmul(hl[c], pl), hl[c].T) + self.r
            si, _ = inv2(s)
            v = z - zp[c]
            v[:, 1] = wrap(v[:, 1])
            d2[:, c] = mahalanobis2(v, si)
        taken_obs: set[int] = set()
        taken_lm: set[int] = set()
        for flat in np.argsort(d2, axis=None, kind="stable").tolist():
            j, c = divmod(flat, len(cands))
            if d2[j, c] > self.assoc_d2:
                break
            if j in taken_obs or c in taken_lm:
                continue
            out[j] = cands[c]
            taken_obs.add(j)
            taken_lm.add(c)
        for j in range(n):
            if j not in taken_obs and np.min(d2[j]) <= self.new_d2:
                out[j] = REJECTED
        return out

    # -- the end ------------------------------------------------------------------------------
    def batch_optimizer(self) -> gtsam.LevenbergMarquardtOptimizer:
        """Levenberg-Marquardt over the whole graph from iSAM2's current estimate: multifrontal QR,
        at most BATCH_MAX_ITERATIONS, a fixed elimination order (``finish``)."""
        keys = [pose_key(k) for k in range(self.scans + 1)] + [landmark_key(i) for i in self.landmarks]
        params = gtsam.LevenbergMarquardtParams()
        params.setOrdering(gtsam.Ordering(keys))
        params.setMaxIterations(BATCH_MAX_ITERATIONS)
        params.setLinearSolverType("MULTIFRONTAL_QR")
        return gtsam.LevenbergMarquardtOptimizer(self.graph, self.isam.calculateEstimate(), params)

    def finish(self) -> Final:
        """The smoothed path (one pose per scan) and map: iSAM2's final estimate, or batch LM from it.

        The batch fit eliminates in a fixed order, the poses in scan order and then the landmarks in
        order of first sighting; χ² is twice the graph's error at the estimate, over the measurement
        dimensions less the variables' (the degrees of freedom). With Huber factors χ² is twice the
        robust cost, which an outlier raises only linearly.
        """
        est = self.isam.calculateEstimate()
        iterations = 0
        if self.final_kind == BATCH:
            opt = self.batch_optimizer()
            est = opt.optimize()
            iterations = int(opt.iterations())
        path = np.empty((self.scans, 3))
        for k in range(1, self.scans + 1):
            p = self._vehicle(est.atPose2(pose_key(k)))
            path[k - 1] = (p.x(), p.y(), p.theta())
        ids = np.array(self.landmarks, dtype=np.int64)
        means = np.array([est.atPoint2(landmark_key(i)) for i in self.landmarks], dtype=np.float64).reshape(-1, 2)
        dof = self.dims - 3 * (self.scans + 1) - 2 * len(self.landmarks)
        return Final(path, ids, means, 2.0 * self.graph.error(est), dof, iterations)

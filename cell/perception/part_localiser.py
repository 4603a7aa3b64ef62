"""Re-localising a known part: a fast ICP path from the expected pose, with the perception
area's global registration as the fallback.

A cell that picks the same part again and again knows roughly where it is: where the last one
was found, or where the feeder puts it. :class:`PartLocaliser` therefore first refines that guess
with point-to-plane ICP on a voxel-down-sampled crop of the depth image around it (tens of ms),
and accepts the result only when the fit passes the fitness / RMSE / point-count thresholds of
``config/cell.yaml`` (``localise``) and the perception area's depth-agreement check. Anything
below them (no guess, the part moved far, other parts next to it) falls back to the perception
area's clutter localisation, :func:`cell.perception.scene_match.localise_in_clutter` (point-pair
votes over the whole scene, each candidate verified by rendering, ICP, calibrated confidence),
which finds the part among other objects or refuses by name (``not_found``, ``ambiguous``).
With several instances of the part in view, the most visible one that the caller's
``reachable`` test accepts is taken.

The fast path uses only the perception area's public pieces: :class:`ModelTemplate` (its
``icp_coarse`` model cloud with exact normals) and ``depth_agreement``; the support plane comes from the calibrated camera pose
(``table_in_camera``), as it does on a calibrated cell.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from cell.errors import CellError
from cell.perception import fast_icp
from cell.perception.errors import PartNotFound, PoseNotConfirmed
from cell.perception.localise import Localisation, localise, prepare_model
from cell.perception.scene_match import localise_in_clutter, prepare_clutter_model
from cell.perception.symmetry import near_revolute_axis


@dataclass(frozen=True)
class FastPathConfig:
    """``config/cell.yaml`` ``localise``: the ICP fast path and its acceptance thresholds.

    Attributes
    ----------
    enabled : bool
        False: always run the global registration.
    crop_margin_m : float
        Crop radius = the model's bounding radius + this [m], around the guessed centre.
    keep_above_m : float
        Points closer than this to the support plane are table [m].
    voxel_m : float
        Scene voxel for the ICP [m]; the model side is the perception area's ``icp_coarse``
        cloud (``icp.coarse_voxel_m``).
    distances_m : tuple of float
        Max correspondence distance of each coarse-to-fine ICP pass [m]; after the first pass
        the crop is re-centred on the refined pose.
    centre_passes : int
        Centroid pre-alignments of the guess before ICP (0: none).
    iterations : int
        ICP iterations per pass.
    min_fitness : float
        Share of the crop's points within the last distance of the model.
    max_rmse_m : float
        RMS distance of those inliers [m].
    min_points : int
        Crop points needed to trust a fit at all.
    alone_share : float
        A clutter pose whose crop has at least this share of its points within
        ``alone_distance_m`` of the model is "alone" and must pass the fast path's check.
    alone_distance_m : float
    rescue_global : bool
        When the global registration's own acceptance rejects its best pose, refine that pose
        with the fast path (and its turn search) and take it when it passes the fast path's
        acceptance (the check that confirms an accepted global pose).
    fallback : str
        When every fast attempt fails: ``"global"`` (the single-part FPFH + RANSAC + ICP,
        confirmed by the fast path's check; the default) or ``"clutter"`` (issue 16's clutter
        localisation; opt-in until its wrong-pose rate meets the target).
    """

    enabled: bool
    crop_margin_m: float
    keep_above_m: float
    voxel_m: float
    distances_m: tuple[float, ...]
    centre_passes: int
    iterations: int
    min_fitness: float
    max_rmse_m: float
    min_points: int
    alone_share: float
    alone_distance_m: float
    rescue_global: bool
    fallback: str


def PartPose(object2camera: np.ndarray, fitness: float, rmse_m: float, n_points: int, method: str,
             fast: dict | None = None, stage_ms: dict | None = None, agreement: float = float("nan"),
             score: float = float("nan"), visible_fraction: float = float("nan"),
             confidence: float = float("nan"), instances: int = 1) -> Localisation:
    """A localised part as the cell's one pose result, :class:`cell.perception.localise.Localisation`
    (``method`` "fast": ICP from the guess, "global": FPFH + RANSAC + ICP fallback, confirmed
    and polished by the fast path's ICP; ``fast``: the fast path's attempts and the fits it
    rejected; ``stage_ms`` [ms]; ``agreement`` NaN when the fast path's fit was already below
    its thresholds)."""
    return Localisation(object2camera, fitness, rmse_m, n_points, agreement=agreement,
                        stage_ms={} if stage_ms is None else stage_ms, method=method, fast=fast, score=score,
                        visible_fraction=visible_fraction, confidence=confidence, instances=instances)


class PartLocaliser:
    """Localiser of one known part (model prepared once, reused for every frame).

    Parameters
    ----------
    model : cell.model.object.ObjectModel
    cfg : FastPathConfig
    loc_cfg : cell.perception.localise.LocalisationConfig
        The perception area's settings (``config/perception.yaml`` ``localisation``) for the
        fallback and for the depth range and pixel stride.
    clutter_cfg : cell.perception.scene_match.ClutterLocalisationConfig
        ``config/perception.yaml`` ``clutter``: the clutter fallback.
    """

    def __init__(self, model, cfg: FastPathConfig, loc_cfg, clutter_cfg):
        self.cfg = cfg
        self.loc_cfg = loc_cfg
        self.template = prepare_model(model, self.loc_cfg)
        # the clutter fallback's template (symmetry scan, verification views) only where it is used
        self.clutter_template = prepare_clutter_model(model, clutter_cfg) if cfg.fallback == "clutter" else None
        pts = np.asarray(model.points, float)
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        self.centre = (lo + hi) / 2  # object frame
        self.radius = float(np.linalg.norm(hi - lo) / 2)
        self._model_points = np.ascontiguousarray(self.template.icp_coarse.points, float)
        _compile_kernels()
        self._model_normals = np.ascontiguousarray(self.template.icp_coarse.normals, float)
        # The fast path's ICP target, bucketed once: cells of the model cloud's own voxel hold
        # about one point each, and the grid reaches the widest correspondence distance
        self._grid = fast_icp.model_grid(self._model_points, self._model_normals,
                                         self.loc_cfg.icp.coarse_voxel_m, max(cfg.distances_m))
        # A part revolute about an axis but for a feature (a mug and its handle): the turns
        # (K, 4, 4) about that axis, tried after every fit (:meth:`_turned`); None otherwise
        at = self.loc_cfg.axis_turns
        # (the fit, ~3 s CPU, is cached on disk per model: a service start reads it)
        self.axis_turns = (near_revolute_axis(model, at.turns_deg, at.fit_turns_deg, at.inlier_m, at.min_share,
                                              at.max_share, at.samples, at.fit_iterations, at.refine_starts,
                                              cache_dir=at.cache_path)
                           if at.enabled else None)
        self._screen_checks = None  # the turn screen's check points (_turn_scores), taken at first use

    # --- the two paths -------------------------------------------------------------------
    def localise(self, frame, guesses, table_in_camera: tuple[np.ndarray, float] | None,
                 exclude_mask: np.ndarray | None = None, reachable=None) -> Localisation:
        """Pose of the part in ``frame``.

        Parameters
        ----------
        frame : drivers.camera.base.RGBDFrame
        guesses : sequence of ndarray (4, 4) or None
            Expected ``object2camera`` poses, tried in order (the last pose found, the feeder's
            nominal pose); ``None`` entries are skipped.
        table_in_camera : (normal (3,), offset) or None
            Support plane ``normal · x + offset = 0`` in the camera frame, normal towards the
            camera side; points within ``keep_above_m`` of it are dropped from the crop.
        exclude_mask : ndarray, shape (H, W), bool, optional
            Pixels to ignore (the demonstrator's hand).
        reachable : callable, optional
            ``reachable(object2camera) -> bool``: among several instances of the part, the most
            visible one for which it holds is taken (default: every instance is reachable).

        Raises
        ------
        cell.perception.errors.PartNotFound, PoseAmbiguous
            From the clutter fallback, when every fast attempt was rejected and the part is not
            found (or no found instance is reachable), or two different poses are equally good.
        """
        t0 = time.perf_counter()
        rejected = []
        tried: list[np.ndarray] = []
        for guess in guesses if self.cfg.enabled else ():
            if guess is None or any(_close(guess, g) for g in tried):
                continue
            tried.append(np.asarray(guess, float))
            try:
                res, src = self._refine(frame, guess, table_in_camera, exclude_mask)
            except _NoPoints as e:
                rejected.append({"reason": str(e)})
                continue
            ok = self._accept(res, frame, exclude_mask)
            res, ok = self._turned(res, ok, src, frame, table_in_camera, exclude_mask)
            res, ok = self._flipped(res, ok, frame, table_in_camera, exclude_mask)
            if ok:
                res.fast = {"attempts": len(tried), "rejected": rejected}
                res.stage_ms["total"] = 1000 * (time.perf_counter() - t0)
                return res
            rejected.append({"fitness": res.fitness, "rmse_m": res.rmse_m, "n_points": res.n_points,
                             "agreement": res.agreement, "reason": "fit below the fast-path thresholds"})
        if self.cfg.fallback == "clutter":
            return self._clutter_fallback(frame, table_in_camera, exclude_mask, reachable, t0, tried, rejected)
        return self._global_fallback(frame, table_in_camera, exclude_mask, t0, tried, rejected)

    def _global_fallback(self, frame, table_in_camera, exclude_mask, t0, tried, rejected) -> Localisation:
        """The single-part global registration (FPFH + RANSAC + ICP), confirmed by the fast path's
        check: the default (``localise.fallback: global``)."""
        t1 = time.perf_counter()
        try:
            g = localise(frame, self.template, self.loc_cfg, exclude_mask=exclude_mask)
        except CellError as e:
            best = e.detail.pop("best_object2camera", None)
            if best is not None and self.cfg.enabled and self.cfg.rescue_global:
                out = self._rescued(frame, np.asarray(best, float), e.detail, table_in_camera, exclude_mask, t0, t1,
                                    tried, rejected)
                if out is not None:
                    return out
            # the perception area's named error, with what the fast path saw before it
            e.detail.update(fast_attempts=len(tried), fast_rejected=rejected)
            raise
        stage = {"fast": 1000 * (t1 - t0), "global": 1000 * (time.perf_counter() - t1)}
        out = PartPose(g.object2camera, g.fitness, g.rmse_m, g.n_points, "global",
                       {"attempts": len(tried), "rejected": rejected}, stage, float(g.agreement))
        if self.cfg.enabled:
            # Confirm (and polish) the global pose with the fast path's camera-facing ICP and its
            # acceptance. On the mug the global registration is sometimes accepted turned 13-56
            # deg about the axis; a correct pose passes this check with fitness ~1.
            t2 = time.perf_counter()
            try:
                pol, src = self._refine(frame, g.object2camera, table_in_camera, exclude_mask)
                ok = self._accept(pol, frame, exclude_mask)
                pol, ok = self._turned(pol, ok, src, frame, table_in_camera, exclude_mask)
                pol, ok = self._flipped(pol, ok, frame, table_in_camera, exclude_mask)
            except _NoPoints as e:
                pol, ok = None, False
                rejected.append({"reason": f"global pose: {e}"})
            stage["confirm"] = 1000 * (time.perf_counter() - t2)
            if not ok:
                seen = {} if pol is None else {"fitness": pol.fitness, "rmse_m": pol.rmse_m,
                                               "agreement": pol.agreement}
                raise PoseNotConfirmed(
                    f"the global registration's pose of '{self.template.name}' (fitness {g.fitness:.3f}, RMSE "
                    f"{g.rmse_m * 1000:.2f} mm) does not pass the ICP check "
                    + (f"(fitness {pol.fitness:.3f}, RMSE {pol.rmse_m * 1000:.2f} mm, agreement {pol.agreement:.2f})"
                       if pol is not None else "(no points near it)"),
                    fast_attempts=len(tried), fast_rejected=rejected, confirm=seen,
                    global_fit={"fitness": g.fitness, "rmse_m": g.rmse_m, "agreement": float(g.agreement)})
            out = PartPose(pol.object2camera, pol.fitness, pol.rmse_m, pol.n_points, "global", out.fast, stage,
                           pol.agreement)
            out.fast["global_fit"] = {"fitness": g.fitness, "rmse_m": g.rmse_m, "agreement": float(g.agreement)}
        stage["total"] = 1000 * (time.perf_counter() - t0)
        return out

    def _rescued(self, frame, object2camera, global_fit: dict, table_in_camera, exclude_mask, t0, t1, tried,
                 rejected) -> Localisation | None:
        """The global registration's best pose that its own acceptance rejected, refined by the
        fast path's camera-facing ICP and its turn search (:meth:`_turned`) and returned when it
        passes the fast path's acceptance, the same check that confirms an accepted global pose
        (``localise.rescue_global``); None otherwise."""
        t2 = time.perf_counter()
        try:
            pol, src = self._refine(frame, object2camera, table_in_camera, exclude_mask)
        except _NoPoints:
            return None
        ok = self._accept(pol, frame, exclude_mask)
        pol, ok = self._turned(pol, ok, src, frame, table_in_camera, exclude_mask)
        pol, ok = self._flipped(pol, ok, frame, table_in_camera, exclude_mask)
        if not ok:
            return None
        stage = {"fast": 1000 * (t1 - t0), "global": 1000 * (t2 - t1), "confirm": 1000 * (time.perf_counter() - t2)}
        fit = {k: float(global_fit[k]) for k in ("fitness", "rmse_m", "agreement") if k in global_fit}
        out = PartPose(pol.object2camera, pol.fitness, pol.rmse_m, pol.n_points, "global",
                       {"attempts": len(tried), "rejected": rejected, "global_fit": fit, "rescued": True}, stage,
                       pol.agreement)
        stage["total"] = 1000 * (time.perf_counter() - t0)
        return out

    def _clutter_fallback(self, frame, table_in_camera, exclude_mask, reachable, t0, tried,
                          rejected) -> Localisation:
        """The clutter localisation (issue 16, ``localise.fallback: clutter``): not the default,
        because at its shipped confidence it still returns wrong poses in generated clutter
        (docs/perception.md)."""
        t1 = time.perf_counter()
        try:
            g = localise_in_clutter(frame, self.clutter_template, exclude_mask=exclude_mask,
                                    table_in_camera=table_in_camera, all_instances=True)
        except CellError as e:
            # the perception area's named error, with what the fast path saw before it
            e.detail.update(fast_attempts=len(tried), fast_rejected=rejected)
            raise
        # several instances: the most visible one the caller can reach
        pick = sorted(g.instances, key=lambda d: -d.visible_fraction)
        ok = [d for d in pick if reachable is None or reachable(d.object2camera)]
        if not ok:
            raise PartNotFound(f"'{self.template.name}': {len(pick)} instance(s) found, none reachable",
                               candidates=g.candidates, instances=len(pick), fast_attempts=len(tried),
                               fast_rejected=rejected)
        d = ok[0]
        stage = {"fast": 1000 * (t1 - t0), "global": 1000 * (time.perf_counter() - t1)}
        stage.update({f"global_{k}": 1000 * v for k, v in g.stage_s.items()})
        out = PartPose(d.object2camera, d.fitness, d.rmse_m, d.n_points, "global",
                       {"attempts": len(tried), "rejected": rejected,
                        "global_fit": {"score": d.score, "visible_fraction": d.visible_fraction,
                                       "confidence": d.confidence, "candidates": g.candidates}},
                       stage, float("nan"), d.score, d.visible_fraction, d.confidence, len(g.instances))
        if self.cfg.enabled:
            # Polish with the fast path's camera-facing ICP where its strict acceptance holds (the
            # part alone in its crop): it is finer than the clutter stage's ICP. With other parts
            # in the crop it does not pass, and the verified clutter pose stands.
            # When the crop holds the part alone, the strict check is required as before (on the
            # mug a pose turned about its axis was seen to pass a global registration):
            # PoseNotConfirmed rather than a pose it does not confirm.
            t2 = time.perf_counter()
            try:
                pol = self.refine(frame, d.object2camera, table_in_camera, exclude_mask)
                passed = self._accept(pol, frame, exclude_mask)
                alone = self._crop_share(frame, d.object2camera, table_in_camera, exclude_mask) >= self.cfg.alone_share
            except _NoPoints:
                pol, passed, alone = None, False, False
            stage["polish"] = 1000 * (time.perf_counter() - t2)
            out.fast["polished"] = passed
            if passed:
                out.object2camera, out.fitness, out.rmse_m, out.n_points = (
                    pol.object2camera, pol.fitness, pol.rmse_m, pol.n_points)
                out.agreement = pol.agreement
            elif alone:
                raise PoseNotConfirmed(
                    f"the clutter localisation's pose of '{self.template.name}' (confidence {d.confidence:.2f}) "
                    f"does not pass the ICP check (fitness {pol.fitness:.3f}, RMSE {pol.rmse_m * 1000:.2f} mm, "
                    f"agreement {pol.agreement:.2f}) although the part is alone in its crop",
                    fast_attempts=len(tried), fast_rejected=rejected,
                    confirm={"fitness": pol.fitness, "rmse_m": pol.rmse_m, "agreement": pol.agreement},
                    global_fit=out.fast["global_fit"])
        stage["total"] = 1000 * (time.perf_counter() - t0)
        return out

    def _turned(self, res: Localisation, ok: bool, src: np.ndarray, frame, table_in_camera,
                exclude_mask) -> tuple[Localisation, bool]:
        """The fit ``res`` (``ok``: it passed :meth:`_accept`; ``src``: its scene points, the
        last ICP pass's) or, for a part with a near-revolute axis (``localisation.axis_turns``),
        a fit from ``res`` turned about that axis, when ``res`` is not convincing.

        A fit that passed with fitness >= ``search_below_fitness`` and agreement >=
        ``search_below_agreement`` stands as it is (a right fit of the mug pays nothing), and so
        does one with fitness below ``search_min_fitness`` (far from the part). Else
        every turn of ``res`` about the axis is scored where it lies (:meth:`_turn_scores`:
        fitness of ``src`` against the model facing the camera x depth agreement, no ICP), the
        ``refine_best`` best are re-fitted by the fast path's ICP, and the one that passes
        :meth:`_accept` with the highest fitness x agreement replaces ``res`` when it beats it
        by ``min_gain`` (a rejected ``res`` scores 0, so a turn can also rescue a refusal). The
        body fits every turn alike; the feature's visible points (fitness) and the free space
        where a wrong turn puts it (agreement) decide. Returns ``(fit, accepted)``."""
        at = self.loc_cfg.axis_turns
        if self.axis_turns is None:
            return res, ok
        if ok and res.fitness >= at.search_below_fitness and res.agreement >= at.search_below_agreement:
            return res, ok
        if res.fitness < at.search_min_fitness:
            return res, ok  # not on the part's body: its turns about the axis are no better guesses
        t = time.perf_counter()
        screen = self._turn_scores(res.object2camera, src, frame, exclude_mask)
        base_score = res.fitness * res.agreement if ok else 0.0
        # only turns that score above the fit itself, scored alike, are worth an ICP
        better = [k for k in np.argsort(-screen[1:], kind="stable")[:at.refine_best] if screen[1 + k] > screen[0]]
        starts = [res.object2camera @ self.axis_turns[k] for k in better]
        return self._best_refit(res, ok, starts, base_score, at.min_gain, "turned", "turns", t,
                                frame, table_in_camera, exclude_mask)

    def _best_refit(self, res: Localisation, ok: bool, starts, base_score: float, min_gain: float,
                    prefix: str, stage_key: str, t: float, frame, table_in_camera,
                    exclude_mask) -> tuple[Localisation, bool]:
        """The fast path's ICP from each start (4, 4) object2camera [m]: the fit that passes
        :meth:`_accept` with the highest fitness x agreement replaces ``res`` when it beats
        ``base_score`` by ``min_gain`` (later ones need only beat the best so far). Its stages
        are kept under ``prefix_``, and the search's time since ``t`` [s] under ``stage_key``.
        Returns ``(fit, accepted)``."""
        best, best_score = res, base_score
        for start in starts:
            try:
                r = self.refine(frame, start, table_in_camera, exclude_mask)
            except _NoPoints:
                continue
            if not self._accept(r, frame, exclude_mask):
                continue
            score = r.fitness * r.agreement
            if score > best_score + (min_gain if best is res else 0.0):
                best, best_score = r, score
        stage = dict(res.stage_ms)
        if best is not res:
            stage.update({f"{prefix}_{k}": v for k, v in best.stage_ms.items()})
            ok = True
        stage[stage_key] = 1000 * (time.perf_counter() - t)
        best.stage_ms = stage
        return best, ok

    def _flipped(self, res: Localisation, ok: bool, frame, table_in_camera, exclude_mask) -> tuple[Localisation, bool]:
        """The fit ``res`` (``ok``: it passed :meth:`_accept`, possibly after :meth:`_turned`) or,
        when it was rejected on the part's body (fitness >= ``flip_search.min_fitness``), the
        best of its flipped twins (the template's ``flips``: 180° about the object axes through
        the box centre and the principal axes through the centroid) refined by the fast path's
        ICP that passes :meth:`_accept`, by fitness x agreement (``localisation.flip_search``).
        ICP from a guess, or the global registration's pose, can settle in a near-twin of the
        pose a few mm off the surface in places; a flip of it fits. An accepted fit pays
        nothing. Returns ``(fit, accepted)``."""
        fs = self.loc_cfg.flip_search
        if ok or not fs.enabled or not res.fitness >= fs.min_fitness:
            return res, ok
        t = time.perf_counter()
        starts = [res.object2camera @ f for f in self.template.flips]
        return self._best_refit(res, ok, starts, -1.0, 0.0, "flipped", "flips", t,
                                frame, table_in_camera, exclude_mask)

    def _turn_scores(self, object2camera: np.ndarray, src: np.ndarray, frame, exclude_mask) -> np.ndarray:
        """Fitness x depth agreement (K + 1,) of the pose ``object2camera`` itself (first) and
        turned by each of the K axis turns, unmoved: the share of the scene points ``src``
        (M, 3; an even subsample of at most ``screen_points``) within ``screen_distance_m`` of
        the model points facing the camera (the ICP's own correspondence search, no step taken)
        times :func:`depth_agreement` on an even subsample of its check points (as many)."""
        at = self.loc_cfg.axis_turns
        src = np.ascontiguousarray(src[::max(1, -(-len(src) // at.screen_points))])
        if self._screen_checks is None:
            tpl = self.template
            step = max(1, -(-len(tpl.check_points) // at.screen_points))
            self._screen_checks = _Checks(tpl.check_points[::step], tpl.check_normals[::step])
        out = np.zeros(len(self.axis_turns) + 1)
        for k, turn in enumerate([np.eye(4), *self.axis_turns]):
            pose = object2camera @ turn
            camera2object = np.linalg.inv(pose)
            facing = fast_icp.facing(self._grid.points, self._grid.normals, camera2object[:3, 3])
            _, fitness, _, _ = fast_icp.icp(src, camera2object, self._grid, facing, at.screen_distance_m, 0, 1e-6, 1e-6)
            if fitness <= 0.0:
                continue
            out[k] = fitness * agreement(frame, self._screen_checks, pose, self.loc_cfg.accept, exclude_mask)
        return out

    def _crop_share(self, frame, object2camera, table_in_camera, exclude_mask) -> float:
        """Share of the crop's points (around ``object2camera``) within ``alone_distance_m`` of
        the model at that pose: ~1 when the part is alone in its crop, lower with neighbours."""
        from scipy.spatial import cKDTree

        pts = self._crop(frame, object2camera, table_in_camera, exclude_mask)
        q = (pts - object2camera[:3, 3]) @ object2camera[:3, :3]
        if not hasattr(self, "_model_tree"):
            self._model_tree = cKDTree(self._model_points)
        return float((self._model_tree.query(q)[0] <= self.cfg.alone_distance_m).mean())

    def _accept(self, r: Localisation, frame, exclude_mask=None) -> bool:
        """Fast-path thresholds (``localise``), then the perception area's render-and-compare
        check (``accept.min_agreement``): the model must not put surface where the camera
        sees through it."""
        c = self.cfg
        if not (r.n_points >= c.min_points and r.fitness >= c.min_fitness and r.rmse_m <= c.max_rmse_m):
            return False
        t = time.perf_counter()
        r.agreement = agreement(frame, self.template, r.object2camera, self.loc_cfg.accept, exclude_mask)
        r.stage_ms["agreement"] = 1000 * (time.perf_counter() - t)
        return r.agreement >= self.loc_cfg.accept.min_agreement

    def refine(self, frame, guess: np.ndarray, table_in_camera=None, exclude_mask=None) -> Localisation:
        """The fast path: crop around the guess, coarse-to-fine point-to-plane ICP against the
        model's camera-facing side, re-cropped around the refined pose before the last pass;
        returns the fit (not yet accepted). See :meth:`_refine`."""
        return self._refine(frame, guess, table_in_camera, exclude_mask)[0]

    def _refine(self, frame, guess: np.ndarray, table_in_camera=None,
                exclude_mask=None) -> tuple[Localisation, np.ndarray]:
        """:meth:`refine`'s fit and the scene points (M, 3) of its last ICP pass [m].

        Only model points whose normal faces the camera at the current pose are matched: a
        thin-walled part (a mug) otherwise has a second ICP minimum about one wall thickness
        away, where the visible outer wall matches the hidden inner one (seen on the built-in
        mug: 6 mm / 6-8 deg off with fitness 0.99 from a guess 1-2 cm away).
        """
        c = self.cfg
        stage = {}
        t = time.perf_counter()
        object2camera = np.asarray(guess, float)
        # One crop one margin wider than asked; the re-centred crops below are taken from its
        # points while they fit inside it (a pixel box deprojected once instead of four times)
        pool = self._pool(frame, object2camera, table_in_camera, exclude_mask)
        pts = self._crop(frame, object2camera, table_in_camera, exclude_mask, pool)
        for _ in range(self.cfg.centre_passes):
            # Centroid pre-alignment: shift the guess (within the support plane) so the centroid
            # of the model's camera-facing points meets the crop's. From 1-2 cm off, ICP alone
            # can settle with a round part turned about its axis; from a few mm it does not.
            # (the facing mask is the ICP's own, fast_icp.facing; then one compiled pass,
            # _centre_shift: the mean of those points placed at the guess, the products through
            # np.dot as numpy's @, the same bits)
            shift = _centre_shift(self._model_points, self._facing_mask(np.linalg.inv(object2camera)),
                                  np.ascontiguousarray(object2camera[:3, :3].T), np.ascontiguousarray(object2camera[:3, 3]),
                                  np.ascontiguousarray(pts, float))
            if table_in_camera is not None:
                shift -= (shift @ table_in_camera[0]) * table_in_camera[0]
            object2camera = object2camera.copy()
            object2camera[:3, 3] += shift
            pts = self._crop(frame, object2camera, table_in_camera, exclude_mask, pool)
        stage["crop"] = 1000 * (time.perf_counter() - t)
        camera2object = np.linalg.inv(object2camera)
        fit, src, hint = None, None, None
        t = time.perf_counter()
        for i, dist in enumerate(c.distances_m):
            if i == len(c.distances_m) - 1 and i > 0:
                # Re-centre the crop on the refined pose: if the part had moved, the first crop
                # held only part of it (the same points again: the same scene cloud, kept)
                re = self._crop(frame, np.linalg.inv(camera2object), table_in_camera, exclude_mask, pool)
                if not np.array_equal(re, pts):
                    pts, src = re, None
            if src is None:
                src = fast_icp.voxel_down(pts, c.voxel_m)
                if len(src) < c.min_points:
                    raise _NoPoints(f"{len(src)} scene points near the expected pose")
                hint = np.full(len(src), -1, np.int64)
            # point-to-plane ICP onto the model points facing the camera at the pose so far
            # (open3d's registration_icp, compiled: cell.perception.fast_icp); the last pass's
            # correspondences of the same scene points are the search's candidates (``hint``:
            # the same correspondences, found in fewer grid cells)
            facing = fast_icp.facing(self._grid.points, self._grid.normals, camera2object[:3, 3])
            camera2object, fitness, rmse, _ = fast_icp.icp(src, camera2object, self._grid, facing, dist,
                                                           c.iterations, 1e-6, 1e-6, hint)
        stage["icp"] = 1000 * (time.perf_counter() - t)
        return PartPose(np.linalg.inv(camera2object), float(fitness), float(rmse), len(src), "fast", None, stage), src

    def _facing_mask(self, camera2object: np.ndarray) -> np.ndarray:
        """Model points (N,) whose normal faces the camera centre (``camera2object``'s translation)."""
        return fast_icp.facing(self._model_points, self._model_normals, camera2object[:3, 3])

    def _facing_points(self, camera2object: np.ndarray) -> np.ndarray:
        """Camera-facing model points (K, 3), object frame."""
        return self._model_points[self._facing_mask(camera2object)]

    def _pool(self, frame, object2camera: np.ndarray, table_in_camera, exclude_mask):
        """The crop of :meth:`_crop` one ``crop_margin_m`` wider: ``(points (N, 3), centre (3,),
        radius)``, or None when it has too few points (then :meth:`_crop` decides)."""
        ctr = object2camera[:3, :3] @ self.centre + object2camera[:3, 3]
        r = self.radius + 2 * self.cfg.crop_margin_m
        try:
            return self._sphere_points(frame, ctr, r, table_in_camera, exclude_mask), ctr, r
        except _NoPoints:
            return None

    def _crop(self, frame, object2camera: np.ndarray, table_in_camera, exclude_mask, pool=None) -> np.ndarray:
        """Depth points (N, 3) [m] within the bounding sphere (+ margin) of the part at
        ``object2camera``, above the support plane; only the sphere's pixel box is deprojected,
        or, when the sphere lies inside ``pool`` (:meth:`_pool`), the pool's points are selected."""
        ctr = object2camera[:3, :3] @ self.centre + object2camera[:3, 3]
        r = self.radius + self.cfg.crop_margin_m
        if pool is not None and np.linalg.norm(ctr - pool[1]) + r <= pool[2]:
            pts = fast_icp.within(pool[0], ctr, r)
            if len(pts) < self.cfg.min_points:
                raise _NoPoints(f"{len(pts)} depth points near the expected pose")
            return pts
        return self._sphere_points(frame, ctr, r, table_in_camera, exclude_mask)

    def _sphere_points(self, frame, ctr: np.ndarray, r: float, table_in_camera, exclude_mask) -> np.ndarray:
        """Depth points (N, 3) [m] within ``r`` of ``ctr`` (camera frame), above the support plane."""
        intr = frame.intrinsics
        if ctr[2] <= r:
            raise _NoPoints("the expected pose is not in front of the camera")
        # pixel box of the sphere (conservative: its silhouette at the nearest depth)
        half_u = intr.fx * r / (ctr[2] - r)
        half_v = intr.fy * r / (ctr[2] - r)
        uc, vc = intr.fx * ctr[0] / ctr[2] + intr.cx, intr.fy * ctr[1] / ctr[2] + intr.cy
        s = self.loc_cfg.pixel_stride
        u0, u1 = int(max(0, np.floor(uc - half_u))), int(min(intr.width, np.ceil(uc + half_u) + 1))
        v0, v1 = int(max(0, np.floor(vc - half_v))), int(min(intr.height, np.ceil(vc + half_v) + 1))
        if u1 - u0 < 2 or v1 - v0 < 2:
            raise _NoPoints("the expected pose is outside the image")
        # every stride-th pixel of the image, not of the box: crops of different boxes sample the
        # same pixels, so a crop taken from a wider one's points is the crop itself
        u0, v0 = u0 - u0 % s, v0 - v0 % s
        # Only the pixels whose depth lies within the sphere's depth range are deprojected (the
        # rest of the box is table or background), in one compiled pass over the box
        # (_box_points): the points of deprojecting the whole box and testing each. The depth
        # range is padded by the radius's 1 % so that float32 rounding cannot drop a point the
        # sphere test keeps.
        if table_in_camera is not None:
            n, off, keep = np.asarray(table_in_camera[0], float), float(table_in_camera[1]), self.cfg.keep_above_m
        else:
            n, off, keep = np.zeros(3), 0.0, -np.inf
        mask = _NO_MASK if exclude_mask is None else np.ascontiguousarray(exclude_mask, np.bool_)
        _compile_kernels()  # a no-op once a localiser was built
        pts = _box_points(np.ascontiguousarray(frame.depth, np.float32), mask, exclude_mask is not None, u0, u1, v0, v1, s,
                          float(intr.fx), float(intr.fy), float(intr.cx), float(intr.cy),
                          np.asarray(ctr, float), float(r), 1.01 * float(r),
                          # the depth limits compared in float32, as numpy compares them with the
                          # float32 depth image
                          np.float32(self.loc_cfg.z_min_m), np.float32(self.loc_cfg.z_max_m), n, off, float(keep))
        if len(pts) < self.cfg.min_points:
            raise _NoPoints(f"{len(pts)} depth points near the expected pose")
        return pts


def _close(a: np.ndarray, b: np.ndarray, tol_m: float = 1e-3, tol_rad: float = 1e-2) -> bool:
    """Two poses within ``tol_m`` / about ``tol_rad`` of each other (the same guess twice)."""
    d = np.linalg.inv(a) @ b
    return float(np.linalg.norm(d[:3, 3])) < tol_m and float(np.abs(d[:3, :3] - np.eye(3)).max()) < tol_rad


_NO_MASK = np.zeros((1, 1), np.bool_)  # _box_points' mask argument when there is none


def _box_points_py(depth, mask, use_mask, u0, u1, v0, v1, s, fx, fy, cx, cy, ctr, r, pad, z_min, z_max,
                n, off, keep_above):
    """Depth points (N, 3) [m] of every ``s``-th pixel of the box ``[v0:v1, u0:u1]`` whose depth
    is within ``pad`` of ``ctr``'s and within ``(z_min, z_max)`` (float32, as the image), not
    masked, within ``r`` of ``ctr`` and more than ``keep_above`` above the plane ``n . x + off``;
    in row-major pixel order (:meth:`PartLocaliser._sphere_points`)."""
    rows = (v1 - v0 + s - 1) // s
    cols = (u1 - u0 + s - 1) // s
    out = np.empty((rows * cols, 3))
    k = 0
    lo, hi = ctr[2] - pad, ctr[2] + pad
    rr = r * r
    # Per row, only the pixels whose ray can meet the sphere of radius ``pad`` (> r by 1 %) are
    # visited: a pixel's point lies on its ray (x / z = (u - cx) / fx, y / z = (v - cy) / fy), so a
    # ray that passes farther than ``pad`` from ``ctr`` holds no point the r-test keeps (the
    # box is the silhouette at the nearest depth: ~40 % of it lies outside the sphere's). The
    # ray (a, b, 1) meets it where (c . d)^2 >= (|c|^2 - pad^2) |d|^2, a quadratic in a; its
    # roots, widened by a stride, bound the columns. Skipped pixels fail the test below anyway:
    # the same points in the same order.
    cc = ctr[0] * ctr[0] + ctr[1] * ctr[1] + ctr[2] * ctr[2] - pad * pad
    for i in range(rows):
        v = v0 + i * s
        b = (v - cy) / fy
        kb = ctr[1] * b + ctr[2]
        qa = ctr[0] * ctr[0] - cc
        qb = 2.0 * ctr[0] * kb
        qc = kb * kb - cc * (b * b + 1.0)
        j0, j1 = 0, cols - 1
        if cc > 0.0 and qa < 0.0:
            disc = qb * qb - 4.0 * qa * qc
            if disc < 0.0:
                continue  # the row's rays all pass the sphere by
            sq = np.sqrt(disc)
            a_lo = (-qb + sq) / (2.0 * qa)  # qa < 0: the smaller root
            a_hi = (-qb - sq) / (2.0 * qa)
            jl = np.int64(np.floor((cx + fx * a_lo - u0) / s)) - 1
            jh = np.int64(np.ceil((cx + fx * a_hi - u0) / s)) + 1
            j0, j1 = max(j0, jl), min(j1, jh)
        for j in range(j0, j1 + 1):
            u = u0 + j * s
            d = depth[v, u]
            if not (d >= lo and d <= hi and d > z_min and d < z_max):
                continue
            if use_mask and mask[v, u]:
                continue
            z = float(d)
            x = (u - cx) * z / fx
            y = (v - cy) * z / fy
            dx, dy, dz = x - ctr[0], y - ctr[1], z - ctr[2]
            if dx * dx + dy * dy + dz * dz > rr:
                continue
            if not (x * n[0] + y * n[1] + z * n[2] + off > keep_above):
                continue
            out[k, 0], out[k, 1], out[k, 2] = x, y, z
            k += 1
    return out[:k].copy()


def _centre_shift_py(model_points, keep, rot_t, trans, pts):
    """The centroid pre-alignment's shift (3,) [m]: ``pts.mean(axis=0)`` minus the mean of the
    model points (N, 3) where ``keep`` (N,) holds (those facing the camera,
    :func:`cell.perception.fast_icp.facing`), placed in the camera frame as
    ``facing @ rot_t + trans`` (``rot_t`` = the guess's rotation transposed, (3, 3)), in
    :meth:`PartLocaliser.refine`'s numpy operations and order (row-by-row means, the product
    through ``np.dot``: numpy's ``@`` calls the same BLAS)."""
    n = model_points.shape[0]
    k = 0
    for i in range(n):
        if keep[i]:
            k += 1
    facing = np.empty((k, 3))
    m = 0
    for i in range(n):
        if keep[i]:
            facing[m, 0], facing[m, 1], facing[m, 2] = model_points[i, 0], model_points[i, 1], model_points[i, 2]
            m += 1
    placed = np.dot(facing, rot_t)
    model_mean = np.zeros(3)
    for i in range(k):
        for a in range(3):
            model_mean[a] += placed[i, a] + trans[a]
    crop_mean = np.zeros(3)
    for i in range(pts.shape[0]):
        for a in range(3):
            crop_mean[a] += pts[i, a]
    out = np.empty(3)
    for a in range(3):
        out[a] = crop_mean[a] / pts.shape[0] - model_mean[a] / k
    return out


def _agreement_py(pts, nrm, depth, mask, use_mask, fx, fy, cx, cy, width, height, bin_px, tol):
    """:func:`cell.perception.localise.depth_agreement` after its two products, in one pass:
    ``pts`` / ``nrm`` (K, 3) are the check points and normals placed in the camera frame by
    numpy exactly as it places them; then its rules, operation for operation: points facing the
    camera (``n . -p > 0``, the three products summed in order as numpy's ``einsum`` sums them)
    in front of it, projected and rounded to pixels (half to even, ``np.round``), those inside
    the image; per ``bin_px`` bin of pixels the nearest depth (its sorted groups' first z is
    their minimum) and the points within ``tol`` of it visible; of those, the share of the
    checkable ones (valid depth, not masked, nothing in front) whose depth agrees within
    ``tol``. 0 when no point is checkable."""
    k = pts.shape[0]
    u = np.empty(k, np.int64)
    v = np.empty(k, np.int64)
    z = np.empty(k)
    m = 0
    for i in range(k):
        px, py, pz = pts[i, 0], pts[i, 1], pts[i, 2]
        s = 0.0
        s += nrm[i, 0] * -px
        s += nrm[i, 1] * -py
        s += nrm[i, 2] * -pz
        if not (s > 0 and pz > 1e-3):
            continue
        uu = np.int64(np.rint(fx * px / pz + cx))
        vv = np.int64(np.rint(fy * py / pz + cy))
        if uu >= 0 and uu < width and vv >= 0 and vv < height:
            u[m], v[m], z[m] = uu, vv, pz
            m += 1
    if m == 0:
        return 0.0
    # the nearest depth per bin, over the bins the points fall in
    b0, b1, c0, c1 = v[0] // bin_px, v[0] // bin_px, u[0] // bin_px, u[0] // bin_px
    for i in range(1, m):
        bv, bu = v[i] // bin_px, u[i] // bin_px
        b0, b1, c0, c1 = min(b0, bv), max(b1, bv), min(c0, bu), max(c1, bu)
    nc = c1 - c0 + 1
    zmin = np.full((b1 - b0 + 1) * nc, np.inf)
    for i in range(m):
        j = (v[i] // bin_px - b0) * nc + (u[i] // bin_px - c0)
        if z[i] < zmin[j]:
            zmin[j] = z[i]
    agree, checkable = 0, 0
    for i in range(m):
        zi = z[i]
        if not zi <= zmin[(v[i] // bin_px - b0) * nc + (u[i] // bin_px - c0)] + tol:
            continue
        d = np.float64(depth[v[i], u[i]])
        if not d > 0:
            continue
        if use_mask and mask[v[i], u[i]]:
            continue
        if d < zi - tol:  # something in front of the object: no evidence
            continue
        checkable += 1
        if abs(d - zi) <= tol:
            agree += 1
    if checkable == 0:
        return 0.0
    return agree / checkable


def agreement(frame, checks, object2camera: np.ndarray, cfg, exclude_mask: np.ndarray | None = None) -> float:
    """:func:`cell.perception.localise.depth_agreement` of ``checks`` (a ``ModelTemplate`` or
    :class:`_Checks`: ``check_points`` / ``check_normals`` (K, 3), object frame) at
    ``object2camera`` (4, 4) in ``frame``, its value to the bit: the same products in numpy,
    the rest one compiled pass (:func:`_agreement_py`; ~0.6 -> ~0.1 ms on the mug's 1500 check
    points). ``cfg``: the ``AcceptConfig``."""
    pts = checks.check_points @ object2camera[:3, :3].T + object2camera[:3, 3]
    nrm = checks.check_normals @ object2camera[:3, :3].T
    intr = frame.intrinsics
    mask = _NO_MASK if exclude_mask is None else np.ascontiguousarray(exclude_mask, np.bool_)
    _compile_kernels()  # a no-op once a localiser was built
    return float(_agreement(np.ascontiguousarray(pts), np.ascontiguousarray(nrm),
                            np.ascontiguousarray(frame.depth, np.float32), mask, exclude_mask is not None,
                            float(intr.fx), float(intr.fy), float(intr.cx), float(intr.cy), int(intr.width),
                            int(intr.height), int(cfg.agreement_bin_px), float(cfg.agreement_tolerance_m)))


_box_points = None  # _box_points_py compiled (numba) by _compile_kernels, at the first localiser's start
_agreement = None  # _agreement_py compiled likewise
_centre_shift = None  # _centre_shift_py compiled likewise


def _compile_kernels() -> None:
    """Compile (or load from numba's on-disk cache) the crop's kernel, once, when a localiser is
    built (the service's start-up), never in a job; not at import, so that the service's
    configuration (which imports this module for :class:`FastPathConfig`) loads no numba
    before the bus serves."""
    global _box_points, _centre_shift, _agreement
    fast_icp.compile_kernels()
    if _box_points is None:
        from numba import njit

        agree = njit(cache=True, nogil=True)(_agreement_py)
        agree(np.zeros((1, 3)), np.zeros((1, 3)), np.zeros((2, 2), np.float32), _NO_MASK, False, 1.0, 1.0, 0.0, 0.0,
              2, 2, 1, 0.0)  # argument types only
        _agreement = agree

        shift = njit(cache=True, nogil=True, error_model="numpy")(_centre_shift_py)  # 0/0 is NaN, as numpy's mean of none
        shift(np.zeros((2, 3)), np.ones(2, np.bool_), np.eye(3), np.zeros(3), np.zeros((2, 3)))
        _centre_shift = shift

        kernel = njit(cache=True, nogil=True)(_box_points_py)
        kernel(np.zeros((2, 2), np.float32), _NO_MASK, False, 0, 2, 0, 2, 1, 1.0, 1.0, 0.0, 0.0, np.zeros(3), 1.0,
               1.0, np.float32(0.1), np.float32(2.0), np.zeros(3), 0.0, 0.0)
        _box_points = kernel


@dataclass(frozen=True)
class _Checks:
    """A subsample of a template's depth-agreement check points, as :func:`depth_agreement`
    reads them (object frame: points (N, 3) [m], unit normals (N, 3))."""

    check_points: np.ndarray
    check_normals: np.ndarray


class _NoPoints(Exception):
    """Internal: the fast path has nothing to fit (the global registration decides)."""

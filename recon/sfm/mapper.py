"""Incremental mapper: initial pair, next-best-view registration, triangulation, local/global BA.

Inputs are image indices 0..n-1 with their keypoints (pixels, COLMAP convention), cameras
(COLMAP model id + unified intrinsics, see ``recon.camera.projection``) and verified inlier matches.
Poses are ``cam_from_world``. Every model found is returned, largest first, with a reason for each
image that stayed out.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace
from functools import cached_property

import cv2
import numpy as np

from recon.camera import CAMERA_MODELS, MODEL_NAMES
from recon.camera.projection import (
    EXTRA_PARAMS,
    FOCAL_PARAMS,
    param_map,
    project,
    unproject,
)
from recon.config import SfmOptions
from recon.geometry.two_view import (
    depths,
    essential_from_pose,
    ray_cosines,
    sampson_errors,
)
from recon.io.database import TwoViewConfig
from recon.sfm.ba import (
    BAOptions,
    BAProblem,
    intrinsics_covariance,
    multiple_correlation,
    observation_errors,
    solve,
)
from recon.sfm.ba_kernels import reprojection_errors
from recon.sfm.structureless import Correspondences, register_structureless
from recon.sfm.tracks import Tracks, build_tracks
from recon.sfm.triangulation import MAX_PAIRS, hypothesis_pairs, triangulate_tracks

_INITIAL_PAIR_CONFIGS = (TwoViewConfig.CALIBRATED, TwoViewConfig.UNCALIBRATED, TwoViewConfig.PLANAR)


@dataclass
class SfmInput:
    keypoints: list[np.ndarray]  # per image (n_i, 2) pixels
    image_camera: np.ndarray  # (n_images,) camera index
    camera_models: list[int]  # COLMAP model id per camera
    camera_unified: np.ndarray  # (n_cameras, 8) initial intrinsics
    geometries: dict  # (i, j) image indices -> recon.io.database.TwoViewGeometry (inliers index i, j)

    @cached_property
    def _flat_keypoints(self) -> tuple[np.ndarray, np.ndarray]:
        """Every image's keypoints in one (N, 2) array, and where each image's start."""
        offset = np.concatenate([[0], np.cumsum([len(k) for k in self.keypoints])]).astype(np.int64)
        flat = np.concatenate(self.keypoints) if self.keypoints else np.zeros((0, 2))
        return flat.astype(np.float64), offset

    def pixels(self, elements: np.ndarray) -> np.ndarray:
        """Keypoint pixels (n, 2) of rows (image index, keypoint index)."""
        flat, offset = self._flat_keypoints
        return flat[offset[elements[:, 0]] + elements[:, 1]]


@dataclass
class Model:
    """One reconstruction: registered poses, triangulated tracks and their active observations."""

    unified: np.ndarray
    R: dict[int, np.ndarray] = field(default_factory=dict)
    t: dict[int, np.ndarray] = field(default_factory=dict)
    points: dict[int, np.ndarray] = field(default_factory=dict)  # track id -> xyz
    active: dict[int, np.ndarray] = field(default_factory=dict)  # track id -> bool per element
    ba_seconds: float = 0.0
    ba_runs: int = 0
    visibility: Visibility | None = field(default=None, repr=False, compare=False)  # the mapper's; None: rebuild

    def xyz(self, track_ids) -> np.ndarray:
        """(n, 3) the points of the given tracks, in order."""
        ids = list(track_ids)
        return np.concatenate(list(map(self.points.__getitem__, ids))).reshape(-1, 3) if ids else np.zeros((0, 3))


class Visibility:
    """A model's points seen from the tracks' side: which tracks have a point (``has``) and, per
    image, how many of its keypoints see one in each cell of a 4×4 grid over the image (``cells``,
    (n_images, 16)). The mapper keeps it up to date as points come and go,
    so that ranking the next images costs O(images), not O(observations), per registration. Also, per
    track, how many registered observations it had when a retriangulation of the growing model last
    tried it (``retried_with``)."""

    def __init__(self, tracks: Tracks, data: SfmInput, point_ids):
        self.tracks = tracks
        n_images = len(data.keypoints)
        # per row of tracks.flat: the cell its keypoint falls in (the initial principal point is the centre)
        size = 2 * data.camera_unified[data.image_camera[tracks.flat[:, 0]], 2:4]
        xy = data.pixels(tracks.flat)
        self.cell_of_row = (np.clip(xy[:, 0] / size[:, 0] * 4, 0, 3).astype(np.int64) * 4
                            + np.clip(xy[:, 1] / size[:, 1] * 4, 0, 3).astype(np.int64))
        self.has = np.zeros(len(tracks.elements), bool)
        self.cells = np.zeros((n_images, 16), np.int64)
        self.retried_with = np.zeros(len(tracks.elements), np.int64)
        self.add(np.fromiter(point_ids, np.int64))

    def add(self, track_ids: np.ndarray) -> None:
        self._update(track_ids[~self.has[track_ids]], True)

    def remove(self, track_ids: np.ndarray) -> None:
        self._update(track_ids[self.has[track_ids]], False)

    def _update(self, track_ids: np.ndarray, added: bool) -> None:
        track_ids = np.unique(track_ids)
        self.has[track_ids] = added
        rows, _ = self.tracks.gather(track_ids)
        images = self.tracks.flat[rows, 0]
        sign = 1 if added else -1
        n = len(self.cells)
        self.cells += sign * np.bincount(images * 16 + self.cell_of_row[rows], minlength=16 * n).reshape(n, 16)


@dataclass
class SfmResult:
    models: list[Model]
    tracks: Tracks
    unregistered: dict[int, str]  # image index -> reason
    parts: list[list[int]] = field(default_factory=list)  # cluster-split runs: the view-graph parts (no overlap)
    failure: str = ""  # without models: why none was built


INIT_HUB_IMAGES = 3  # initial pair: every pair of this many best-connected images is a candidate
WEAK_PAIR_SHARE = 0.25  # registration order: an image is tried last while its registered pairs have < this × the
# inliers of its strongest pair with an unregistered image
CHEIRALITY_MIN_PARALLAX_DEG = 1.0  # pair check: where rays meet at a smaller angle, noise decides the depths' sign


class IncrementalMapper:
    def __init__(self, data: SfmInput, options: SfmOptions, log: logging.Logger | None = None, progress=None):
        self.data = data
        self.opt = options
        self.log = log or logging.getLogger("recon.sfm")
        self.progress = progress
        self.n_images = len(data.keypoints)
        self.tracks = build_tracks([len(k) for k in data.keypoints],
                                   {k: g.inliers for k, g in data.geometries.items()})
        free = set()
        if not options.fix_intrinsics:
            if options.refine_focal:
                free |= FOCAL_PARAMS
            if options.refine_extra:
                free |= EXTRA_PARAMS
        self.param_maps = [param_map(m, free) for m in data.camera_models]
        # the principal point is refined, if asked, only in the final bundle adjustment
        self.final_free = free | ({"cx", "cy"} if options.refine_principal_point and free else set())
        self.final_maps = [param_map(m, self.final_free) for m in data.camera_models]
        self.fixed_maps = [param_map(m, set()) for m in data.camera_models]
        self.failures: dict[int, str] = {}
        self.init_failure = ""  # why the last search found no initial pair
        self.pairs_of: dict[int, list[tuple[int, int]]] = {}  # image -> the keys of its verified pairs
        for pair, g in data.geometries.items():
            if len(g.inliers):
                for image in pair:
                    self.pairs_of.setdefault(image, []).append(pair)

    @property
    def tracks(self) -> Tracks:
        return self._tracks

    @tracks.setter
    def tracks(self, tracks: Tracks) -> None:
        self._tracks = tracks
        # see _normalised_rows: per row of tracks.flat its normalised coordinates, and the version of
        # its camera's intrinsics they were unprojected with (an index in intrinsics_versions)
        self.row_normalised = np.zeros((len(tracks.flat), 2))
        self.row_version = np.full(len(tracks.flat), -1, np.int64)
        self.intrinsics_versions: dict[tuple[int, bytes], int] = {}

    # --- helpers --------------------------------------------------------------------------------
    def _normalised(self, model: Model, image: int, kp_idx: np.ndarray) -> np.ndarray:
        """Normalised coordinates of an image's keypoints (``_normalised_groups`` of one group)."""
        return self._normalised_groups(model, [(image, kp_idx)])

    def _normalised_rows(self, model: Model, rows: np.ndarray) -> np.ndarray:
        """Normalised coordinates (n, 2) of rows of ``tracks.flat``, each unprojected once per value
        of its camera's intrinsics."""
        cams = self.data.image_camera[self.tracks.flat[rows, 0]]
        for cam in np.unique(cams):
            key = (int(cam), model.unified[cam].tobytes())
            version = self.intrinsics_versions.setdefault(key, len(self.intrinsics_versions))
            mine = rows[cams == cam]
            stale = mine[self.row_version[mine] != version]
            if len(stale):
                self.row_normalised[stale] = unproject(self.data.pixels(self.tracks.flat[stale]), model.unified[cam])
                self.row_version[stale] = version
        return self.row_normalised[rows]

    def _visibility(self, model: Model) -> Visibility:
        if model.visibility is None:
            model.visibility = Visibility(self.tracks, self.data, model.points)
        return model.visibility

    def _triangulated(self, model: Model) -> np.ndarray:
        """Per track: whether the model has its point (read only)."""
        return self._visibility(model).has

    def _triangulate(self, model: Model, tracks, anchor: int | None = None) -> int:
        """Robust triangulation of the tracks' registered observations (``recon.sfm.triangulation``);
        returns how many got a point. Observations that disagree with a track's point (a wrong match
        joined into the track) stay inactive. With ``anchor`` (an image that every track has an
        observation in: the one just registered), only the pairs with that observation propose
        points: the others were tried when the track had one image less."""
        tracks = np.asarray(tracks, np.int64)
        registered = np.zeros(self.n_images, bool)
        registered[list(model.R)] = True
        rows, owner = self.tracks.gather(tracks)
        reg = registered[self.tracks.flat[rows, 0]]
        rows, owner = rows[reg], owner[reg]
        counts = np.bincount(owner, minlength=len(tracks))
        first = np.cumsum(counts) - counts
        if anchor is not None:  # each track's (first) observation in the anchor image first
            at = np.flatnonzero(self.tracks.flat[rows, 0] == anchor)
            tracks_of, where = np.unique(owner[at], return_index=True)
            at = at[where]
            rows[first[tracks_of]], rows[at] = rows[at], rows[first[tracks_of]]
        elements = self.tracks.flat[rows]
        # anchored: the pairs with the first observation, never a subset
        pool, pool_start = _hypothesis_pool(counts if anchor is None else np.zeros(0, np.int64))
        R_of, t_of = self._pose_table(model)
        points, good, keep = triangulate_tracks(
            first, counts, elements[:, 0], self._normalised_rows(model, rows), self.data.pixels(elements),
            self.data.image_camera[elements[:, 0]], R_of, t_of, model.unified, anchor is not None, pool,
            pool_start, self.opt.max_reproj_error, self.opt.min_tri_angle_deg)
        for k in np.flatnonzero(keep):
            track = int(tracks[k])
            active = np.zeros(self.tracks.start[track + 1] - self.tracks.start[track], bool)
            mine = slice(first[k], first[k] + counts[k])
            active[rows[mine][good[mine]] - self.tracks.start[track]] = True
            model.points[track] = points[k]
            model.active[track] = active
        self._visibility(model).add(tracks[keep])
        return int(keep.sum())

    def _pose_table(self, model: Model) -> tuple[np.ndarray, np.ndarray]:
        """The registered poses by image index, (n_images, 3, 3) and (n_images, 3); zero elsewhere."""
        R_of = np.zeros((self.n_images, 3, 3))
        t_of = np.zeros((self.n_images, 3))
        for i in model.R:
            R_of[i], t_of[i] = model.R[i], model.t[i]
        return R_of, t_of

    def _obs_errors(self, model: Model, X: np.ndarray, elements: np.ndarray, poses=None):
        """Reprojection errors (pixels) and depths of point(s) X — one (3,) or one per element — in
        the images of ``elements`` (rows of image index, keypoint index); ``poses``: ``_pose_table(model)``
        where the caller has it."""
        R_of, t_of = poses if poses is not None else self._pose_table(model)
        points = np.ascontiguousarray(np.broadcast_to(X, (len(elements), 3)), np.float64)
        return reprojection_errors(R_of, t_of, points, model.unified, np.ascontiguousarray(elements[:, 0], np.int64),
                                   np.arange(len(elements)), self.data.pixels(elements),
                                   np.asarray(self.data.image_camera, np.int64))

    # --- initialisation -------------------------------------------------------------------------
    def _initial_pair(self, excluded: set[int]):
        """Best pair by inliers × triangulation angle among unexcluded images; returns (i, j, R, t).

        Candidates: the ``init_max_candidates`` pairs with most inliers, and every pair of the
        ``INIT_HUB_IMAGES`` images with most inliers in all (as COLMAP, which tries each partner of
        its best-connected images): along a sequence the pairs with most inliers are all neighbours
        with the smallest baselines, and the wider pairs they leave out are the good ones."""
        usable = sorted(
            ((len(g.inliers), k) for k, g in self.data.geometries.items()
             if g.config in _INITIAL_PAIR_CONFIGS and k[0] not in excluded and k[1] not in excluded
             and len(g.inliers) >= self.opt.init_min_inliers),
            reverse=True,
        )
        total = np.zeros(self.n_images)
        for n_inl, (i, j) in usable:
            total[i] += n_inl
            total[j] += n_inl
        hubs = set(np.argsort(-total, kind="stable")[:INIT_HUB_IMAGES].tolist())
        candidates = usable[: self.opt.init_max_candidates] + [
            c for c in usable[self.opt.init_max_candidates:] if c[1][0] in hubs or c[1][1] in hubs]
        evaluated = []  # (median triangulation angle, points in front, pair and pose)
        for n_inl, (i, j) in candidates:
            g = self.data.geometries[(i, j)]
            model = Model(self.data.camera_unified.copy())
            n1 = self._normalised(model, i, g.inliers[:, 0])
            n2 = self._normalised(model, j, g.inliers[:, 1])
            focal = model.unified[self.data.image_camera[[i, j]], :2].mean()
            E, mask = cv2.findEssentialMat(n1, n2, np.eye(3), cv2.USAC_MAGSAC, 0.9999,
                                           self.opt.max_reproj_error / focal)
            if E is None or E.shape != (3, 3):
                continue
            _, R, t, pose_mask = cv2.recoverPose(E, n1, n2, np.eye(3), mask=mask)
            t = t.ravel()
            ok = pose_mask.ravel() > 0
            if ok.sum() < self.opt.init_min_inliers:
                continue
            angles = _ray_angles_deg(_triangulate_two(n1[ok], n2[ok], R, t), np.zeros(3), -R.T @ t)
            evaluated.append((float(np.median(angles)), int(ok.sum()), (i, j, R, t)))
        # forward motion (a street) gives small angles everywhere: relax the angle before giving up
        for min_angle in (self.opt.init_min_tri_angle_deg, self.opt.init_min_tri_angle_deg / 2, 1.0):
            scored = [(n * min(1.0, angle / 10.0), pair) for angle, n, pair in evaluated if angle >= min_angle]
            if scored:
                return max(scored, key=lambda x: x[0])[1]
        self.init_failure = self._no_initial_pair_reason(excluded, candidates, evaluated)
        return None

    def _no_initial_pair_reason(self, excluded: set[int], candidates: list, evaluated: list) -> str:
        """Why no initial pair was found among the images not in ``excluded``, for the user."""
        remaining = self.n_images - len(excluded)
        pairs = [(k, g) for k, g in self.data.geometries.items()
                 if k[0] not in excluded and k[1] not in excluded and len(g.inliers)]
        if pairs:
            shifts = [float(np.median(np.linalg.norm(self.data.keypoints[i][g.inliers[:, 0]]
                                                     - self.data.keypoints[j][g.inliers[:, 1]], axis=1)))
                      for (i, j), g in pairs]
            if max(shifts) < 1.0:
                return (f"no initial pair: all {remaining} images are copies of one photo (matched features move "
                        f"by {max(shifts):.2f} px at most)")
        if evaluated:
            return (f"no initial pair: triangulation angles below 1° (the largest median angle of "
                    f"{len(evaluated)} pairs is {max(a for a, _, _ in evaluated):.2f}°): the cameras barely move")
        if candidates:
            return f"no initial pair: no relative pose could be estimated for the {len(candidates)} best pairs"
        most = max((len(g.inliers) for _, g in pairs), default=0)
        return (f"no initial pair: no pair of the {remaining} images has the {self.opt.init_min_inliers} verified "
                f"inliers an initial pair needs (most: {most})")

    # --- registration ---------------------------------------------------------------------------
    def _next_images(self, model: Model, excluded: set[int]) -> list[tuple[float, int, int]]:
        """Unregistered images ranked by visible triangulated points × their spread over a 4×4 grid,
        as (score, visible points, image), best first."""
        vis = self._visibility(model)
        visible = vis.cells.sum(axis=1)
        candidate = visible > 0
        candidate[list(model.R)] = False
        candidate[list(excluded)] = False
        images = np.nonzero(candidate)[0]
        count = visible[images]
        score = count * np.count_nonzero(vis.cells[images], axis=1) / 16.0
        return sorted(zip(score.tolist(), count.tolist(), images.tolist()), reverse=True)

    def _contradiction(self, model: Model, image: int, R: np.ndarray, t: np.ndarray) -> tuple[int, int]:
        """(inliers fitted, inliers contradicted) of the image's verified pairs with registered images
        under the relative poses that pose (R, t) implies: a pair contradicts it where fewer than half
        of its inliers fit, that is lie within ``max_reproj_error`` of the epipolar geometry (Sampson)
        and, where their rays meet at ``CHEIRALITY_MIN_PARALLAX_DEG`` or more, in front of both cameras.
        The epipolar geometry alone does not tell a pose from its twin turned 180° about the baseline
        (the twisted pair): walking along a courtyard's wall, that twin looks at the opposite one."""
        pairs = [(pair, 0 if pair[0] == image else 1) for pair in self.pairs_of.get(image, [])]
        pairs = [(pair, k) for pair, k in pairs if pair[1 - k] in model.R]
        if not pairs:
            return 0, 0
        inliers = [self.data.geometries[pair].inliers.astype(np.int64) for pair, _ in pairs]
        x_new = self._normalised_groups(model, [(image, np.concatenate([m[:, k] for m, (_, k) in zip(inliers, pairs)]))])
        x_other = self._normalised_groups(model, [(pair[1 - k], m[:, 1 - k]) for m, (pair, k) in zip(inliers, pairs)])
        threshold = self.opt.max_reproj_error / model.unified[self.data.image_camera[image], :2].mean()
        fitted = contradicted = offset = 0
        for m, (pair, k) in zip(inliers, pairs):
            rows = slice(offset, offset + len(m))
            offset += len(m)
            R_new_from_other = R @ model.R[pair[1 - k]].T
            t_new_from_other = t - R_new_from_other @ model.t[pair[1 - k]]
            x1, x2 = x_other[rows], x_new[rows]
            fits = np.abs(sampson_errors(essential_from_pose(R_new_from_other, t_new_from_other), x1, x2)) < threshold
            z1, z2 = depths(R_new_from_other, t_new_from_other, x1, x2)
            low_parallax = ray_cosines(R_new_from_other, x1, x2) > np.cos(np.radians(CHEIRALITY_MIN_PARALLAX_DEG))
            fit = int(np.count_nonzero(fits & (((z1 > 0) & (z2 > 0)) | low_parallax)))
            if fit < 0.5 * len(m):
                contradicted += len(m) - fit
            else:
                fitted += fit
        return fitted, contradicted

    def _weakly_linked(self, model: Model, image: int) -> bool:
        """Whether the image's verified pairs with registered images all have fewer than
        ``WEAK_PAIR_SHARE`` × the inliers of its strongest pair with an unregistered one."""
        best = [0, 0]  # the most inliers with a registered image, with an unregistered one
        for pair in self.pairs_of.get(image, []):
            other = pair[0] if pair[1] == image else pair[1]
            k = 0 if other in model.R else 1
            best[k] = max(best[k], len(self.data.geometries[pair].inliers))
        return best[0] < WEAK_PAIR_SHARE * best[1]

    def _normalised_groups(self, model: Model, groups: list[tuple[int, np.ndarray]]) -> np.ndarray:
        """Normalised coordinates of groups (image, its keypoint indices), concatenated: the keypoints
        in tracks from the rows' cache (``_normalised_rows``, one call), the others (an initial pair's
        or a structure-less registration's inliers outside any track) unprojected each time."""
        tracks = [self.tracks.of_keypoint[i][k] for i, k in groups]
        inside = np.concatenate(tracks) >= 0
        out = np.empty((len(inside), 2))
        out[inside] = self._normalised_rows(model, np.concatenate(
            [self.tracks.start[tr[tr >= 0]] + self.tracks.slot_of_keypoint[i][k[tr >= 0]]
             for (i, k), tr in zip(groups, tracks)]))
        offset = 0
        for (i, k), tr in zip(groups, tracks):
            if (tr < 0).any():
                out[offset + np.flatnonzero(tr < 0)] = unproject(self.data.keypoints[i][k[tr < 0]],
                                                                 model.unified[self.data.image_camera[i]])
            offset += len(k)
        return out

    def _register(self, model: Model, image: int) -> bool:
        """PnP on the 2D-3D matches; where that fails, or where its pose contradicts the image's verified
        pairs with registered images (``max_pair_contradiction``: on repeated structure, PnP on the
        points of a look-alike place puts the image there), the structure-less fallback, whose pose
        starts from the image's strongest registered pair."""
        tr = self.tracks.of_keypoint[image]
        kps = np.nonzero(tr >= 0)[0]
        kps = kps[self._triangulated(model)[tr[kps]]]
        if len(kps) < self.opt.abs_pose_min_inliers:
            reason = f"only {len(kps)} triangulated points visible (need {self.opt.abs_pose_min_inliers})"
            return self._register_structureless(model, image, kps, reason)
        X = model.xyz(tr[kps].tolist())
        uv = self._normalised(model, image, kps)
        focal = model.unified[self.data.image_camera[image], :2].mean()
        ok, rvec, tvec, inliers = cv2.solvePnPRansac(
            X, uv, np.eye(3), None, iterationsCount=2000, reprojectionError=self.opt.abs_pose_max_error / focal,
            confidence=0.9999, flags=cv2.SOLVEPNP_AP3P)
        n_inl = 0 if inliers is None else len(inliers)
        if not ok or n_inl < self.opt.abs_pose_min_inliers or n_inl < self.opt.abs_pose_min_inlier_ratio * len(kps):
            reason = f"pose from {len(kps)} 2D-3D matches has only {n_inl} inliers"
            return self._register_structureless(model, image, kps, reason)
        inl = inliers.ravel()
        rvec, tvec = cv2.solvePnPRefineLM(X[inl], uv[inl], np.eye(3), None, rvec, tvec)
        R, t = cv2.Rodrigues(rvec)[0], tvec.ravel()
        if self.opt.max_pair_contradiction:
            fitted, contradicted = self._contradiction(model, image, R, t)
            if contradicted > self.opt.max_pair_contradiction * fitted:
                reason = (f"PnP pose ({n_inl} of {len(kps)} inliers) contradicted by its pairs with registered "
                          f"images: {contradicted} of their inliers against {fitted} fitted")
                return self._register_structureless(model, image, kps, reason)
        model.R[image], model.t[image] = R, t
        self._attach_observations(model, image, kps)
        return True

    def _register_structureless(self, model: Model, image: int, kps: np.ndarray, reason: str) -> bool:
        """Pose from the verified matches with registered images (``recon.sfm.structureless``)."""
        pairs = []
        for other in model.R:
            g = self.data.geometries.get((min(image, other), max(image, other)))
            if g is not None and len(g.inliers):
                k_new, k_reg = (g.inliers[:, 0], g.inliers[:, 1]) if image < other else (g.inliers[:, 1], g.inliers[:, 0])
                pairs.append((other, k_new.astype(int), k_reg.astype(int)))
        if not pairs:
            self.failures[image] = reason
            return False
        tr = self.tracks.of_keypoint[image]
        reference = max(pairs, key=lambda p: len(p[1]))[0]
        c = Correspondences(
            X=model.xyz(tr[kps].tolist()),
            uv=self._normalised(model, image, kps) if len(kps) else np.zeros((0, 2)),
            R=np.concatenate([np.repeat(model.R[o][None], len(kn), 0) for o, kn, _ in pairs]),
            t=np.concatenate([np.repeat(model.t[o][None], len(kn), 0) for o, kn, _ in pairs]),
            x_new=self._normalised_groups(model, [(image, kn) for _, kn, _ in pairs]),
            x_reg=self._normalised_groups(model, [(o, kr) for o, _, kr in pairs]),
            image=np.concatenate([np.full(len(kn), o) for o, kn, _ in pairs]),
        )
        focal = model.unified[self.data.image_camera[image], :2].mean()
        pose = register_structureless(c, reference, model.R[reference], model.t[reference], focal,
                                      self.opt.abs_pose_max_error, self.opt.max_reproj_error)
        # as many inliers as PnP needs, half of them fixing the one unknown the rotation leaves
        need = self.opt.abs_pose_min_inliers
        if pose is None or pose.scale_support < need / 2 or pose.inliers_2d.sum() + pose.inliers_3d.sum() < need:
            support = 0 if pose is None else pose.scale_support
            self.failures[image] = (f"{reason}; from 2D-2D matches with {len(pairs)} registered images, only "
                                    f"{support} correspondences fix its distance (need {need / 2:.0f})")
            return False
        model.R[image], model.t[image] = pose.R, pose.t
        self._attach_observations(model, image, kps)
        self.log.info(f"[sfm] image {image} registered from 2D-2D matches ({reason})")
        return True

    def _attach_observations(self, model: Model, image: int, kps: np.ndarray) -> None:
        """Activate the new image's observations of triangulated tracks that its pose agrees with."""
        tracks = self.tracks.of_keypoint[image][kps].astype(int)
        if len(tracks):
            X = model.xyz(tracks.tolist())
            err, depth = self._obs_errors(model, X, np.c_[np.full(len(kps), image), kps])
            agree = (err < self.opt.max_reproj_error) & (depth > 0)
            for track, slot in zip(tracks[agree], self.tracks.slot_of_keypoint[image][kps][agree]):
                model.active[int(track)][slot] = True
        self.failures.pop(image, None)

    def _triangulate_image(self, model: Model, image: int) -> int:
        tr = self.tracks.of_keypoint[image]
        tracks = np.unique(tr[tr >= 0])
        return self._triangulate(model, tracks[~self._triangulated(model)[tracks]], anchor=image)

    def _retriangulate(self, model: Model, growing: bool = False) -> int:
        """Triangulate the tracks without a point. While the model grows (``growing``: after each global
        BA), a track is tried again only if it has more registered observations than when the last such
        retriangulation tried it: one that failed with the same observations is left to the final ones."""
        vis = self._visibility(model)
        candidates = np.flatnonzero(~vis.has)
        if growing:
            registered = np.zeros(self.n_images, bool)
            registered[list(model.R)] = True
            counts = np.bincount(self.tracks.track_of_row, registered[self.tracks.flat[:, 0]],
                                 len(vis.has)).astype(np.int64)
            candidates = candidates[counts[candidates] > vis.retried_with[candidates]]
            vis.retried_with[candidates] = counts[candidates]
        return self._triangulate(model, candidates)

    def _triangulate_afresh(self, model: Model) -> None:
        """Drop the model's points and triangulate every track again from the current poses. A point
        triangulated from earlier poses (a global mapper's coarse ones) keeps the observations those
        poses chose: the wrong point's, where a wrong pair (alike façades) joined two points' tracks,
        and none of those that a bend of the poses put beyond the threshold."""
        model.points.clear()
        model.active.clear()
        model.visibility = None
        self._retriangulate(model)

    # --- bundle adjustment ----------------------------------------------------------------------
    def _problem(self, model: Model, variable: set[int] | None, fixed: set[int], maps: list[np.ndarray]):
        """The BA problem of the model's images (``variable``: only those and the points they see) with
        the intrinsics free as ``maps`` says; also its image and point ids and the rows of
        ``tracks.flat`` of its observations. None without points."""
        images = sorted(model.R)
        img_index = np.full(self.n_images, -1)
        img_index[images] = np.arange(len(images))
        if variable is None:
            point_ids = list(model.points)
        else:  # the points of the window's images' tracks (not all the model's: a local BA stays local)
            seen = np.unique(np.concatenate([self.tracks.of_keypoint[i] for i in variable]))
            seen = seen[seen >= 0]
            point_ids = seen[self._triangulated(model)[seen]].tolist()
        rows, owner = self.tracks.active_rows(point_ids, model.active)
        if variable is not None:
            in_window = np.zeros(self.n_images, bool)
            in_window[list(variable)] = True
            chosen = np.zeros(len(point_ids), bool)
            chosen[owner[in_window[self.tracks.flat[rows, 0]]]] = True
            renumber = np.cumsum(chosen) - 1
            point_ids = [p for p, c in zip(point_ids, chosen) if c]
            keep = chosen[owner]
            rows, owner = rows[keep], renumber[owner[keep]]
        if not point_ids:
            return None
        elements = self.tracks.flat[rows]
        oi, op, xy = img_index[elements[:, 0]], owner, self.data.pixels(elements)
        var = np.array([(variable is None or img in variable) and img not in fixed for img in images])
        problem = BAProblem(
            R=np.stack([model.R[i] for i in images]), t=np.stack([model.t[i] for i in images]),
            points=model.xyz(point_ids), unified=model.unified,
            param_maps=maps, obs_image=oi, obs_point=op, obs_xy=xy,
            image_camera=self.data.image_camera[images], variable_images=var,
        )
        return problem, images, point_ids, rows

    def _bundle_adjust(self, model: Model, variable: set[int] | None, refine_intrinsics: bool,
                       fixed: set[int], final: bool = False, last: bool | None = None,
                       maps: list[np.ndarray] | None = None, loss_scale: float | None = None) -> None:
        """One BA of the model's images (``variable``: only those, a local BA); ``final`` frees the
        principal point (``maps``: as given instead); ``last`` (default: ``final``) uses the final
        tolerance and ``loss_scale`` (default: ``ba_loss_scale``)."""
        maps = maps or (self.final_maps if final else self.param_maps if refine_intrinsics else self.fixed_maps)
        built = self._problem(model, variable, fixed, maps)
        if built is None:
            return
        problem, images, point_ids, rows = built
        if variable is not None:  # local: a few iterations, the global ones finish the job
            ba = BAOptions(self.opt.growth_ba_loss_scale, self.opt.local_ba_max_iterations, 1e-4)
        else:
            last = final if last is None else last
            tolerance = self.opt.final_ba_function_tolerance if last else self.opt.ba_function_tolerance
            scale = (loss_scale or self.opt.ba_loss_scale) if last else self.opt.growth_ba_loss_scale
            ba = BAOptions(scale, self.opt.ba_max_iterations, tolerance)
        report = solve(problem, ba)
        model.ba_seconds += report.seconds
        model.ba_runs += 1
        for k, img in enumerate(images):
            model.R[img], model.t[img] = problem.R[k], problem.t[k]
        model.points.update(zip(point_ids, problem.points))
        self._filter(model, problem, point_ids, rows)

    def _filter(self, model: Model, problem: BAProblem, point_ids: list[int], rows: np.ndarray) -> None:
        """After a BA (``_problem``'s ``problem``, ``point_ids`` and ``rows``, already copied into the
        model): drop observations over the reprojection threshold, and points that lost support or angle."""
        owner = problem.obs_point
        X = problem.points[owner]
        errors, depths = observation_errors(problem)
        bad = (errors >= self.opt.max_reproj_error) | (depths <= 0)
        ids = np.asarray(point_ids, np.int64)
        for n in np.nonzero(bad)[0]:
            track = int(ids[owner[n]])
            model.active[track][rows[n] - self.tracks.start[track]] = False
        # unit rays from the camera centres of the kept observations, for the largest angle per point
        centre = -np.einsum("nji,nj->ni", problem.R, problem.t)
        kept, kept_owner = ~bad, owner[~bad]
        rays = X[kept] - centre[problem.obs_image[kept]]
        rays /= np.maximum(np.linalg.norm(rays, axis=1, keepdims=True), 1e-12)
        counts = np.bincount(kept_owner, minlength=len(point_ids))
        first = np.cumsum(counts) - counts
        drop = counts < 2
        cos_min = np.cos(np.radians(self.opt.min_tri_angle_deg))
        bound = _length_bounds(counts)
        for L in np.unique(bound[counts >= 2]):
            mine = np.nonzero((bound == L) & (counts >= 2))[0]
            # (T, L, 3), a point with fewer rays padded with repeats of its last one
            r = rays[first[mine][:, None] + np.minimum(np.arange(L), counts[mine][:, None] - 1)]
            drop[mine] = (r @ r.transpose(0, 2, 1)).min(axis=(1, 2)) > cos_min
        for n in np.nonzero(drop)[0]:
            del model.points[point_ids[n]], model.active[point_ids[n]]
        self._visibility(model).remove(ids[drop])

    # --- driver ---------------------------------------------------------------------------------
    def run(self) -> SfmResult:
        models = []
        used: set[int] = set()
        while len(models) < self.opt.max_models and self.n_images - len(used) >= 2:
            model = self._reconstruct(used)
            if model is None:
                for i in set(range(self.n_images)) - used:
                    self.failures.setdefault(i, "no initial image pair among the remaining images (too few inliers "
                                                f"≥ {self.opt.init_min_inliers} or triangulation angles < 1°)")
                break
            if len(model.R) >= self.opt.min_model_size:
                models.append(model)
            used |= set(model.R)
        models.sort(key=lambda m: len(m.R), reverse=True)
        failure = ""
        if not models:
            failure = self.init_failure or (f"no model reached sfm.min_model_size = {self.opt.min_model_size} "
                                            "images")
        registered = set().union(*[set(m.R) for m in models]) if models else set()
        reasons = {}
        for i in range(self.n_images):
            if i not in registered:
                has_pair = any(i in k and len(g.inliers) for k, g in self.data.geometries.items())
                reasons[i] = self.failures.get(i) or ("no verified image pair" if not has_pair
                                                      else "its matches connect to no reconstructed model")
        return SfmResult(models, self.tracks, reasons, failure=failure)

    def _reconstruct(self, used: set[int]) -> Model | None:
        init = self._initial_pair(used)
        if init is None:
            return None
        i, j, R, t = init
        model = Model(self.data.camera_unified.copy())
        model.R[i], model.t[i] = np.eye(3), np.zeros(3)
        model.R[j], model.t[j] = R, t
        fixed = {i}
        self.log.info(f"[sfm] model {len(used) and 'next' or 'first'}: initial pair {i}, {j}")
        tr_i = self.tracks.of_keypoint[i]
        self._triangulate(model, np.unique(tr_i[tr_i >= 0]))
        self._bundle_adjust(model, None, refine_intrinsics=False, fixed=fixed)
        last_global = 2
        excluded = set(used)
        tries: dict[int, int] = {}
        while True:
            registered = False
            candidates = [image for _, _, image in self._next_images(model, excluded)[: self.opt.max_register_trials]
                          if tries.get(image, 0) < self.opt.max_tries_per_image]
            # first the images whose strongest pairs are registered: one whose registered pairs are weak
            # against a pair with an unregistered image may see the model only through look-alikes
            for image in sorted(candidates, key=lambda i: self._weakly_linked(model, i)):  # stable: rank kept
                if self._register(model, image):
                    registered = True
                    break
                tries[image] = tries.get(image, 0) + 1
            if not registered:
                break
            if self.progress:
                self.progress(len(model.R))
            self._triangulate_image(model, image)
            if len(model.R) >= self.opt.global_ba_growth * last_global:
                self._bundle_adjust(model, None, refine_intrinsics=True, fixed=fixed)
                self._retriangulate(model, growing=True)
                last_global = len(model.R)
            else:
                self._bundle_adjust(model, self._local_window(model, image), refine_intrinsics=False, fixed=fixed)
            tries.clear()  # the model grew: images that failed may register now
        self._finish(model, fixed)
        return model

    def refine_merged(self, model: Model, final: bool = True) -> None:
        """A model assembled from refined poses (merged clusters) or estimated ones (the global
        mapper): every track triangulated afresh, one global BA, retriangulate, and (``final``) the
        final BA."""
        fixed = {min(model.R)}
        self._triangulate_afresh(model)
        self._bundle_adjust(model, None, refine_intrinsics=True, fixed=fixed)
        self._retriangulate(model)
        if final:
            self.final_bundle_adjustment(model)

    def final_bundle_adjustment(self, model: Model) -> None:
        """The final BA of a model whose first image is the fixed one."""
        self._final_bundle_adjustment(model, {min(model.R)})

    def coarse_refine(self, model: Model, factors: tuple[float, ...]) -> None:
        """For poses too far off for the usual thresholds (a global mapper's): per factor, triangulate
        and run a global BA with the reprojection threshold and the loss scale multiplied by it."""
        options = self.opt
        for factor in factors:
            self.opt = replace(options, max_reproj_error=factor * options.max_reproj_error,
                               ba_loss_scale=factor * options.ba_loss_scale,
                               growth_ba_loss_scale=factor * options.ba_loss_scale)
            try:
                self._retriangulate(model)
                self._bundle_adjust(model, None, refine_intrinsics=True, fixed={min(model.R)})
            finally:
                self.opt = options

    def _finish(self, model: Model, fixed: set[int]) -> None:
        """Two rounds of global BA and retriangulation, then the final BA, all filtering at
        ``final_max_reproj_error_sigmas`` times the errors' σ where that is below ``max_reproj_error``:
        under Gaussian noise no good observation lies beyond it, and what does (a wrong match that
        reprojects within a few pixels, a keypoint off its point) pulls the poses."""
        options = self.opt
        sigmas = options.final_max_reproj_error_sigmas
        threshold = sigmas * self._error_sigma(model) if sigmas else 0.0
        if 0 < threshold < options.max_reproj_error:
            self.log.info(f"[sfm] final rounds filter at {threshold:.2f} px ({sigmas:g} × the reprojection "
                          "errors' σ)")
            self.opt = replace(options, max_reproj_error=threshold)
        try:
            for _ in range(2):
                self._bundle_adjust(model, None, refine_intrinsics=True, fixed=fixed)
                self._retriangulate(model)
            self._final_bundle_adjustment(model, fixed)
        finally:
            self.opt = options

    def _final_bundle_adjustment(self, model: Model, fixed: set[int]) -> None:
        """Global BA at the final loss and tolerance, with the principal point free (if asked) for the
        cameras whose principal point the data determines (``_final_maps``), and kept only where it
        stays within ``max_principal_point_shift`` of the image size — else the BA is redone with it
        fixed. (The temple's true principal point is 3 % off centre and found; a drift far beyond what
        real cameras have means it was not observable.)"""
        sigma = self._error_sigma(model)
        scale = self._final_loss_scale(sigma)
        maps = self._final_maps(model, fixed, scale, sigma)
        before = (model.unified.copy(), dict(model.R), dict(model.t), dict(model.points),
                  {p: a.copy() for p, a in model.active.items()})
        self._bundle_adjust(model, None, refine_intrinsics=True, fixed=fixed, final=True, maps=maps,
                            loss_scale=scale)
        size = 2 * before[0][:, 2:4].max(axis=1)  # the image size, about twice the initial principal point
        shift = np.linalg.norm(model.unified[:, 2:4] - before[0][:, 2:4], axis=1)
        if np.all(shift <= self.opt.max_principal_point_shift * size):
            return
        self.log.info(f"[sfm] principal point moved {shift.max():.1f} px: kept fixed in the final BA")
        model.unified, model.R, model.t, model.points, model.active = before
        model.visibility = None
        self._bundle_adjust(model, None, refine_intrinsics=True, fixed=fixed, last=True, loss_scale=scale)

    def _final_loss_scale(self, sigma: float) -> float:
        """The final BA's Cauchy scale (px): ``ba_loss_scale``, or ``ba_loss_scale_sigmas`` times
        ``sigma``, the robust σ of the model's reprojection errors (``_error_sigma``), where that is
        larger. Below the noise, the loss weighs good observations down as if they were outliers: the
        poses come out less accurate, and as most residuals lie where the loss is concave, the BA
        converges slowly."""
        if not self.opt.ba_loss_scale_sigmas:
            return self.opt.ba_loss_scale
        scale = max(self.opt.ba_loss_scale, self.opt.ba_loss_scale_sigmas * sigma)
        if scale > self.opt.ba_loss_scale:
            self.log.info(f"[sfm] final BA loss scale {scale:.2f} px ({self.opt.ba_loss_scale_sigmas:g} × the "
                          f"reprojection errors' σ of {sigma:.2f} px)")
        return scale

    def _error_sigma(self, model: Model) -> float:
        """The robust σ (px) of the model's reprojection errors: their median over that of a 2-D
        Gaussian's error norm (1.1774 σ); 0 without points."""
        point_ids = list(model.points)
        if not point_ids:
            return 0.0
        rows, owner = self.tracks.active_rows(point_ids, model.active)
        X = model.xyz(point_ids)[owner]
        errors, _ = self._obs_errors(model, X, self.tracks.flat[rows], self._pose_table(model))
        return float(np.median(errors)) / GAUSSIAN_MEDIAN_ERROR

    def _final_maps(self, model: Model, fixed: set[int], loss_scale: float, sigma: float) -> list[np.ndarray]:
        """The final BA's free intrinsics: ``final_maps``, but a principal-point coordinate stays fixed
        where the data does not determine it, in the covariance of the final BA's estimate
        (``recon.sfm.ba.intrinsics_covariance``, under its ``loss_scale``): where its multiple correlation
        with the camera's other intrinsics exceeds ``max_principal_point_correlation``, or its standard
        deviation (times ``sigma``, the errors' σ) exceeds ``max_principal_point_deviation`` × the image size.
        Looking down at a survey from one tilt, the principal point's coordinate along the tilt and the
        focal length fit the images almost equally well (correlation 0.9999; on the real sets 0.45 at
        most, around a ring at one height 0.98); a few views of one wall leave the coordinate across it
        to the tilt of every camera (4 % of the image size; the real sets: 0.3 % at most). Freed, it
        drifts."""
        if not {"cx", "cy"} <= self.final_free:
            return self.final_maps
        cameras = sorted(set(self.data.image_camera[list(model.R)].tolist()))
        built = self._problem(model, None, fixed, self.final_maps)
        if built is None:
            return self.final_maps
        covariance = intrinsics_covariance(built[0], BAOptions(loss_scale), cameras)
        maps, held = list(self.final_maps), []
        for c in cameras:
            if covariance[c] is None:
                continue
            model_id = self.data.camera_models[c]
            names = [n for n in CAMERA_MODELS[MODEL_NAMES[model_id]][1] if n in self.final_free]
            correlation = multiple_correlation(covariance[c])
            deviation = sigma * np.sqrt(np.diag(covariance[c])) / (2 * self.data.camera_unified[c, 2:4].max())
            weak = {n: f"correlation {r:.4f}, deviation {100 * d:.2f} %"
                    for n, r, d in zip(names, correlation, deviation) if n in ("cx", "cy")
                    and (r > self.opt.max_principal_point_correlation or d > self.opt.max_principal_point_deviation)}
            if weak:
                maps[c] = param_map(model_id, self.final_free - set(weak))
                held.append(", ".join(f"{n} of camera {c + 1} ({why})" for n, why in sorted(weak.items())))
        if held:
            listed = ", ".join(held) if len(held) <= 3 else f"{len(held)} cameras, e.g. {held[0]}"
            self.log.info(f"[sfm] principal point kept fixed where the data does not determine it: {listed}")
        return maps

    def _local_window(self, model: Model, image: int) -> set[int]:
        """The new image and the registered images sharing most triangulated points with it."""
        tr = self.tracks.of_keypoint[image]
        tracks = np.unique(tr[tr >= 0])
        tracks = tracks[self._triangulated(model)[tracks]]
        rows, _ = self.tracks.active_rows([int(t) for t in tracks], model.active)
        others = self.tracks.flat[rows, 0]
        others = others[others != image]
        # images in order of first appearance, then by count (a stable sort), as a dict tally gives
        seen, first = np.unique(others, return_index=True)
        by_appearance = np.argsort(first, kind="stable")
        seen, counts = seen[by_appearance], np.bincount(others)[seen[by_appearance]]
        best = seen[np.argsort(-counts, kind="stable")][: self.opt.local_ba_images - 1]
        return {image, *(int(b) for b in best)}


GAUSSIAN_MEDIAN_ERROR = float(np.sqrt(2 * np.log(2)))  # median norm of a 2-D N(0, I) error


def _length_bounds(counts: np.ndarray) -> np.ndarray:
    """Per count, the size its group is padded to: the next of 2, 3, 4, 6, 8, 12, 16, … (at most
    1.5 times the count)."""
    power = 2 ** np.ceil(np.log2(np.maximum(counts, 2))).astype(np.int64)
    return np.where(3 * power // 4 >= counts, 3 * power // 4, power)


def _hypothesis_pool(counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``triangulate_tracks``' ``pool`` and ``pool_start`` for tracks of these lengths: the
    ``hypothesis_pairs`` of each length with more than ``MAX_PAIRS`` pairs."""
    lengths = [int(n) for n in np.unique(counts) if n * (n - 1) // 2 > MAX_PAIRS]
    pool_start = np.full(max(lengths, default=0) + 1, -1, np.int64)
    pool = [np.zeros((0, 2), np.int64)]
    for k, n in enumerate(lengths):
        pool_start[n] = k * MAX_PAIRS
        pool.append(hypothesis_pairs(n))
    return np.concatenate(pool), pool_start


def _triangulate_two(n1, n2, R, t) -> np.ndarray:
    P1 = np.hstack([np.eye(3), np.zeros((3, 1))])
    P2 = np.hstack([R, t.reshape(3, 1)])
    X = cv2.triangulatePoints(P1, P2, n1.T.astype(float), n2.T.astype(float))
    return (X[:3] / np.where(np.abs(X[3]) < 1e-12, 1e-12, X[3])).T


def _ray_angles_deg(X: np.ndarray, c1: np.ndarray, c2: np.ndarray) -> np.ndarray:
    r1, r2 = X - c1, X - c2
    cos = (r1 * r2).sum(1) / np.maximum(np.linalg.norm(r1, axis=1) * np.linalg.norm(r2, axis=1), 1e-12)
    return np.degrees(np.arccos(np.clip(cos, -1, 1)))


def load_compiled_loops() -> None:
    """Load the mapper's compiled loops (Numba: its start-up, and the kernels from its cache, compiling
    them into it the first time) by running them once on a toy problem of three images: start-up, as
    importing pycolmap loads COLMAP's compiled code."""
    build_tracks([2, 2], {(0, 1): np.array([[0, 0], [1, 0]])})  # two keypoints of one image joined: split
    angles = np.radians([0.0, 10.0, 20.0])
    R = np.stack([np.array([[np.cos(a), 0, -np.sin(a)], [0, 1, 0], [np.sin(a), 0, np.cos(a)]]) for a in angles])
    t = np.tile([0.0, 0.0, 4.0], (3, 1))
    X = np.array([[x, y, z] for x in (-1.0, 1.0) for y in (-1.0, 1.0) for z in (-0.5, 0.5)])
    unified = np.array([[500.0, 500.0, 320.0, 240.0, 0.0, 0.0, 0.0, 0.0]])
    oi, op = np.repeat(np.arange(3), len(X)), np.tile(np.arange(len(X)), 3)
    xy = project(np.einsum("nij,nj->ni", R[oi], X[op]) + t[oi], unified[0])
    solve(BAProblem(R, t, X + 0.01, unified, [param_map(2, {"f", "k"})], oi, op, xy, np.zeros(3, np.int64),
                    np.array([False, True, True])), BAOptions(max_iterations=2))
    by_point = np.argsort(op, kind="stable")
    Xc = np.einsum("nij,nj->ni", R[oi], X[op]) + t[oi]
    first = np.arange(0, len(oi), 3)
    for anchored in (False, True):
        triangulate_tracks(first, np.full(len(X), 3), oi[by_point], (Xc[:, :2] / Xc[:, 2:])[by_point], xy[by_point],
                           np.zeros(len(oi), np.int64), R, t, unified, anchored, np.zeros((0, 2), np.int64),
                           np.zeros(1, np.int64), 4.0, 1.5)

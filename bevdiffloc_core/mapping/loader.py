"""The map a :class:`~bevdiffloc_core.params.LocalizerParams` names, loaded, checked and ready to verify.

``map_file(params)``: the file (``map: ""`` = ``model.map.npz`` beside the checkpoint, ``none`` = no
map); ``load_verifier(params, estimator)``: the :class:`MapVerifier` of that map, checked against the
model's map frame (None for the model alone); ``verifier_config(params)``: the verifier's settings
from the parameters (the node's names, one parameter file).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from bevdiffloc_core.mapping.matcher import MapMatcher, MatcherConfig
from bevdiffloc_core.mapping.pointmap import PointMap, map_path_for
from bevdiffloc_core.mapping.remote import MapProcess, RemoteVerifier
from bevdiffloc_core.mapping.verifier import (
    UNCALIBRATED_COVARIANCE_SCALE,
    UNCALIBRATED_VERIFY_RATIO,
    MapVerifier,
    VerifierConfig,
)
from bevdiffloc_core.params import LocalizerParams, checkpoint_path

__all__ = ["map_file", "load_verifier", "start_map_process", "verifier_config", "matcher_config",
           "calibrated"]


def calibrated(params: LocalizerParams, point_map: PointMap | None) -> tuple[float, list[float]]:
    """The verification threshold and registration covariance scales [xy, yaw] in effect: the
    parameters where they are > 0, else the map's calibration (``build_map --calibrate``), else the
    uncalibrated defaults (0.9, [44, 3.1])."""
    cal = (point_map.info.get("calibration") if point_map is not None else None) or {}
    ratio = params.verify_ratio or float(cal.get("verify_ratio") or UNCALIBRATED_VERIFY_RATIO)
    fitted = cal.get("registration_covariance_scale") or UNCALIBRATED_COVARIANCE_SCALE
    scale = [float(v) if v > 0 else float(f) for v, f in zip(params.registration_covariance_scale, fitted,
                                                            strict=True)]
    return ratio, scale


def matcher_config(params: LocalizerParams) -> MatcherConfig:
    """The registration's settings from the localizer parameters (fixed once the map is built)."""
    return MatcherConfig(track_points=int(params.tracking_points))


def verifier_config(params: LocalizerParams, base: VerifierConfig | None = None,
                    point_map: PointMap | None = None) -> VerifierConfig:
    """The verifier's settings from the localizer parameters (the rest from ``base``); a parameter
    left at 0 takes ``point_map``'s calibration (:func:`calibrated`)."""
    ratio, scale = calibrated(params, point_map)
    return replace(base or VerifierConfig(), accept_ratio=ratio,
                   early_accept_ratio=max(params.early_accept_ratio, ratio),
                   max_hypotheses=params.max_hypotheses, neighbours=params.neighbour_hypotheses,
                   turn_neighbours=params.turn_hypotheses,
                   heading_retry_deg=params.heading_retry_deg,
                   cov_scale_xy=scale[0],
                   cov_scale_yaw=scale[1],
                   cov_floor_xy=params.registration_covariance_floor[0],
                   cov_floor_yaw=params.registration_covariance_floor[1])


def load_verifier(params: LocalizerParams, estimator, checkpoint_name: str = "the checkpoint",
                  process: MapProcess | None = None) -> MapVerifier | RemoteVerifier | None:
    """The map verifier for ``params.map`` ("" = the checkpoint's own map, ``none`` = no map) or None.

    The map is checked against the estimator's ``map_info`` (MapError when it belongs to another
    map frame). A missing checkpoint map with ``map: ""`` gives None (the model alone) for models
    shipped without one; a named map that is missing raises MapError. With ``map_process`` the
    registration runs in a process of its own (``mapping.remote``; ``process``: one started already,
    :func:`start_map_process`), whose build the caller waits for (``RemoteVerifier.wait_ready``).
    """
    path = map_file(params)
    if path is None or (not path.is_file() and params.map == ""):
        if process is not None:
            process.stop()
        return None
    try:
        point_map = PointMap.load(path)
        point_map.check_against(estimator.map_info, checkpoint_name)
        config = verifier_config(params, point_map=point_map)
    except BaseException:
        if process is not None:
            process.stop()
        raise
    if params.map_process:
        return RemoteVerifier(path, point_map, matcher_config(params), config, process=process)
    if process is not None:
        process.stop()
    return MapVerifier(MapMatcher(point_map, matcher_config(params)), config)


def start_map_process(params: LocalizerParams) -> MapProcess | None:
    """The registration process of ``params``' map, started now (it loads and builds the map while
    the caller loads the model), or None: no ``map_process``, or no map file."""
    path = map_file(params)
    if not params.map_process or path is None or not path.is_file():
        return None
    return MapProcess(path, matcher_config(params))


def map_file(params: LocalizerParams) -> Path | None:
    """The map file ``params.map`` names: "" = beside the checkpoint (``model.map.npz``), ``none`` = None."""
    if params.map.lower() == "none":
        return None
    if params.map == "":
        return map_path_for(checkpoint_path(params.checkpoint))
    return Path(params.map)

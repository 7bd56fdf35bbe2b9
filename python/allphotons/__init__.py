"""allphotons in Python: the same reconstruction, localization and run store as the
``allphotons`` command line, on NumPy arrays, and a client for a running daemon.

- :func:`reconstruct` -- a through-scattering measurement (``histogram.npy`` layout) to the
  fields of ``allphotons recon``'s ``result.json``, with the images as arrays.
- :func:`localize` -- a relay-wall image to the fields of ``allphotons localize``'s
  ``result.json``.
- :func:`load_run`, :func:`load_scan` -- a run of the crash-safe store (summed as
  ``runs export`` sums it) and a stage-scan folder, as arrays and dicts.
- :class:`Client` -- ``allphotons serve``'s HTTP API: status, acquire, abort, live snapshots.

Scenes are given one way everywhere: a ``str`` is the text of a ``scene.toml``; a
``pathlib.Path`` (any ``os.PathLike``) is a ``scene.toml`` file. Files the scene names
(``sensor.irf``, an illumination image, ``wall_points.npy``, a gain map) are read relative to
``base_dir``: by default the scene file's folder, or the working directory for scene text.

Bad input raises :class:`Error` (a ``ValueError``) whose message names the file, key or array
at fault, as the command line's does.
"""

import os
from pathlib import Path

import numpy as np

from . import _native
from ._native import Error, __version__
from .client import Client, ApiError

__all__ = [
    "reconstruct",
    "localize",
    "load_run",
    "load_scan",
    "Client",
    "ApiError",
    "Error",
    "__version__",
]


def _scene_args(scene, base_dir, what):
    """(text, file, base_dir) for the native functions."""
    if isinstance(scene, os.PathLike):
        path = Path(scene)
        base = Path(base_dir) if base_dir is not None else (path.parent if str(path.parent) else Path("."))
        return None, str(path), str(base)
    if isinstance(scene, str):
        base = Path(base_dir) if base_dir is not None else Path(".")
        return scene, None, str(base)
    raise TypeError(
        f"{what} must be scene.toml text (str) or a path to the file (pathlib.Path), "
        f"not {type(scene).__name__}"
    )


def _float64(array, ndim, what, layout):
    a = np.ascontiguousarray(array, dtype=np.float64)
    if a.ndim != ndim:
        raise Error(f"{what} has {a.ndim} axes, shape {a.shape}; expected {ndim} axes {layout}")
    return a


def reconstruct(histogram, scene, *, model="full-slab", background=None, weights=None, base_dir=None):
    """Reconstructs a through-scattering measurement, as ``allphotons recon`` does.

    histogram: counts, shape (rows, columns, time bins) = (y, x, t), the layout of
        ``histogram.npy``; converted to float64.
    scene: ``scene.toml`` text (``str``) or a path to the file (``pathlib.Path``).
    model: ``"full-slab"`` (the default), ``"thesis"``, ``"perforated-sheet"`` or ``"auto"``
        (``recon --model``).
    background: ``None`` (the default, ``off``), ``"off"`` or ``"uniform"`` (``--background``).
    weights: ``None`` (the default, ``relative``), ``"relative"``, ``"thesis"``,
        ``"discrepancy"`` or ``"sure"`` (``--weights``).

    Returns a dict with the fields of ``result.json`` (``mu_s_prime_per_mm``,
    ``mu_a_per_mm``, their sigmas, ``low_confidence_reasons``, ``provenance``, ...; ``files``
    is empty because nothing is written) and the images as (rows, columns) float64 arrays:
    ``target``, ``target_raw``, ``time_averaged``, ``early`` (the ``.npy`` files ``recon``
    writes).
    """
    h = _float64(histogram, 3, "histogram", "(rows, columns, time bins)")
    text, file, base = _scene_args(scene, base_dir, "scene")
    return _native.reconstruct(h, text, file, base, str(model), background, weights)


def localize(image, wall, *, method="parametric", max_tags=5, seed=0, base_dir=None):
    """Localizes hidden tags from a relay-wall image, as ``allphotons localize`` does.

    image: counts per wall pixel, shape (rows, columns) (``image.npy``).
    wall: the tag folder's ``scene.toml`` (its ``[wall]``, ``[localize]`` and reflector
        tables) as text (``str``) or a path (``pathlib.Path``); a ``[wall] points`` file is read
        relative to ``base_dir``.
    method: ``"parametric"`` (the default), ``"omp"`` or ``"nnls"`` (``--method``).
    max_tags, seed: ``--max-tags`` (5) and ``--seed`` (0).

    Returns a dict with the fields of ``result.json`` (``k``, ``tags`` with ``position_m``,
    ``uncertainty_m``, ..., ``criteria``, ``provenance``) and ``model_image``, the fitted
    model as a (rows, columns) float64 array.
    """
    img = _float64(image, 2, "image", "(rows, columns)")
    text, file, base = _scene_args(wall, base_dir, "wall")
    return _native.localize(img, text, file, base, str(method), int(max_tags), int(seed))


def load_run(path_or_id, store="runs"):
    """Loads a run of the crash-safe store, summed as ``allphotons runs export`` sums it.

    path_or_id: the run's folder (a path holding ``manifest.json``) or its id in ``store``.
    store: the store's folder (``--store``, default ``runs``) when an id is given.

    Returns a dict: ``run_id``, ``manifest`` (``manifest.json`` as a dict), ``histogram``
    (rows, columns, time bins) float64, ``photons``, ``histogram_records``,
    ``export_note`` (what ``export.json`` says: photons against the manifest, damage) and
    ``detections``: for a photon-mode run (``acquire --photon-mode``, ``import ptu --store``)
    every detection as read by the reader ``runs export --format photon-hdf5`` uses, a dict of
    parallel NumPy arrays ``pixel`` (uint16, ``row * cols + column``), ``code`` (uint16, the
    TDC code), ``frame`` (uint64, the device frame counter) and ``flags`` (uint16, the frame's
    marker flags), with ``rows``, ``cols``, ``codes``, ``count``, ``records`` (photon records
    read) and ``in_window`` (the photons of the histogram records); None for a run without
    detections.
    """
    p = Path(path_or_id)
    if (p / "manifest.json").is_file() or (p / "records.log").is_file():
        parent = p.resolve().parent
        return _native.load_run(str(parent), p.resolve().name)
    return _native.load_run(str(store), str(path_or_id))


def load_scan(path):
    """Loads a stage-scan folder (``allphotons scan --out DIR`` or the daemon's
    ``<store>/scans/<id>``).

    Returns a dict: ``id``, ``setup`` (``scan.json``: the plan, the wall), ``points`` (each
    recorded point and repeat as in ``points/PPPP-RR.json``, with its counted ``image`` as a
    (rows, columns) float64 array) and ``report`` (``report.json`` once the scan is complete,
    else None).
    """
    return _native.load_scan(str(Path(path)))

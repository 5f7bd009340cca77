"""Read the official MANO pickles without chumpy, and without trusting them.

``MANO_RIGHT.pkl`` / ``MANO_LEFT.pkl`` are Python 2 pickles of a dict holding
numpy arrays, a scipy.sparse CSC matrix (``J_regressor``) and chumpy ``Ch``
objects (e.g. ``shapedirs``). Unpickling normally imports chumpy and would run
whatever callable the file names. :class:`RestrictedUnpickler` only resolves an
allow-list of globals; numpy reconstruction helpers map to the real (safe)
numpy functions, while ``chumpy.ch.Ch`` and the scipy sparse classes map to
inert state holders that are converted to plain arrays afterwards. Any other
global raises :class:`ManoPickleError` naming the file and the global.
"""

from __future__ import annotations

import codecs
import pickle
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse as sp

from .procedural import NUM_JOINTS, HandTemplate

# MANO vertex ids of the fingertips (thumb, index, middle, ring, pinky), the
# same for the left and the right mesh.
MANO_TIP_IDS = np.array([744, 320, 443, 554, 671], dtype=np.int64)


class ManoPickleError(ValueError):
    """A MANO pickle is malformed or references a global that is not allowed."""


class _StateHolder:
    """Inert stand-in for a pickled object: records its state, runs nothing."""

    kind = "object"

    def __new__(cls, *args: Any, **kwargs: Any) -> "_StateHolder":
        return object.__new__(cls)

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        pass

    def __setstate__(self, state: Any) -> None:
        self.state = state


class _ChumpyArray(_StateHolder):
    kind = "chumpy.Ch"


class _SparseMatrix(_StateHolder):
    kind = "scipy.sparse"


def _np_reconstruct(subtype, shape, dtype):
    if subtype is not np.ndarray:
        raise pickle.UnpicklingError(f"numpy reconstruct of {subtype!r} is not allowed")
    return np.ndarray.__new__(np.ndarray, shape, dtype)


def _copyreg_reconstructor(cls, base, state):
    # protocol 0/1 object creation; only our inert holders may be created
    if not (isinstance(cls, type) and issubclass(cls, _StateHolder)) or base is not object:
        raise pickle.UnpicklingError(f"copy_reg._reconstructor of {cls!r} is not allowed")
    return cls()


def _codecs_encode(obj, encoding="utf-8", errors="strict"):
    # Python 3 writes bytes in protocol < 3 pickles as _codecs.encode(str, "latin1")
    if codecs.lookup(encoding).name not in ("latin-1", "iso8859-1", "utf-8"):
        raise pickle.UnpicklingError(f"_codecs.encode with encoding {encoding!r} is not allowed")
    return codecs.encode(obj, encoding, errors)


def _numpy_attr(*names: str):
    """First available attribute path (numpy 2 moved numpy.core to numpy._core)."""
    import importlib

    for name in names:
        module, attr = name.rsplit(".", 1)
        try:
            return getattr(importlib.import_module(module), attr)
        except (ImportError, AttributeError):
            continue
    raise ImportError(names[0])


def _allowed_globals() -> dict[tuple[str, str], Any]:
    scalar = _numpy_attr("numpy._core.multiarray.scalar", "numpy.core.multiarray.scalar")
    frombuffer = _numpy_attr("numpy._core.numeric._frombuffer", "numpy.core.numeric._frombuffer")
    table: dict[tuple[str, str], Any] = {
        ("numpy", "ndarray"): np.ndarray,
        ("numpy", "dtype"): np.dtype,
        ("__builtin__", "set"): set,
        ("builtins", "set"): set,
        ("__builtin__", "object"): object,
        ("builtins", "object"): object,
        ("copy_reg", "_reconstructor"): _copyreg_reconstructor,
        ("copyreg", "_reconstructor"): _copyreg_reconstructor,
        ("_codecs", "encode"): _codecs_encode,
        ("chumpy.ch", "Ch"): _ChumpyArray,
        ("scipy.sparse.csc", "csc_matrix"): _SparseMatrix,
        ("scipy.sparse._csc", "csc_matrix"): _SparseMatrix,
        ("scipy.sparse.csr", "csr_matrix"): _SparseMatrix,
        ("scipy.sparse._csr", "csr_matrix"): _SparseMatrix,
    }
    for mod in ("numpy.core.multiarray", "numpy._core.multiarray"):
        table[(mod, "_reconstruct")] = _np_reconstruct
        table[(mod, "scalar")] = scalar
    for mod in ("numpy.core.numeric", "numpy._core.numeric"):
        table[(mod, "_frombuffer")] = frombuffer
    return table


class RestrictedUnpickler(pickle.Unpickler):
    """Unpickler that resolves only allow-listed globals (see module docstring)."""

    def __init__(self, file, source: str = "<pickle>") -> None:
        super().__init__(file, encoding="latin1")
        self._source = source
        self._allowed = _allowed_globals()

    def find_class(self, module: str, name: str) -> Any:
        try:
            return self._allowed[(module, name)]
        except KeyError:
            raise ManoPickleError(
                f"{self._source}: refusing to unpickle global '{module}.{name}'; only numpy arrays, "
                "scipy sparse matrices and chumpy Ch arrays are allowed in a MANO model file"
            ) from None

    def persistent_load(self, pid: Any) -> Any:
        raise ManoPickleError(f"{self._source}: persistent ids are not allowed in a MANO model file")


def _plain(obj: Any, source: str, key: str) -> Any:
    """Turn state holders into numpy arrays / dense matrices."""
    if isinstance(obj, _ChumpyArray):
        state = getattr(obj, "state", None)
        if not isinstance(state, dict) or "x" not in state:
            raise ManoPickleError(f"{source}: field '{key}' is a chumpy object without array data ('x')")
        return np.asarray(_plain(state["x"], source, key), dtype=np.float64)
    if isinstance(obj, _SparseMatrix):
        state = getattr(obj, "state", None)
        try:
            fmt = state.get("format", "csc")
            shape = tuple(state.get("_shape", state.get("shape")))
            parts = (np.asarray(state["data"]), np.asarray(state["indices"]), np.asarray(state["indptr"]))
        except (AttributeError, KeyError, TypeError) as exc:
            raise ManoPickleError(f"{source}: field '{key}' is a malformed sparse matrix") from exc
        cls = sp.csr_matrix if fmt == "csr" else sp.csc_matrix
        return cls(parts, shape=shape).toarray()
    if isinstance(obj, dict):
        return {k: _plain(v, source, str(k)) for k, v in obj.items()}
    return obj


def load_mano_dict(path: str | Path) -> dict[str, Any]:
    """Safely unpickle a MANO model file into a dict of plain numpy arrays."""
    path = Path(path)
    with open(path, "rb") as fh:
        try:
            data = RestrictedUnpickler(fh, source=str(path)).load()
        except ManoPickleError:
            raise
        except Exception as exc:  # truncated / corrupt file, wrong format
            raise ManoPickleError(f"{path}: not a readable MANO pickle ({exc})") from exc
    if not isinstance(data, dict):
        raise ManoPickleError(f"{path}: expected a dict at the top level, got {type(data).__name__}")
    return _plain(data, str(path), "<root>")


def load_mano_template(path: str | Path, side: str | None = None) -> HandTemplate:
    """Read ``MANO_RIGHT.pkl`` / ``MANO_LEFT.pkl`` into a :class:`HandTemplate`.

    side: "right"/"left"; when None it is taken from the file name (``LEFT``
    anywhere in the name means left, otherwise right).
    """
    path = Path(path)
    d = load_mano_dict(path)
    need = ("v_template", "f", "shapedirs", "J_regressor", "weights", "kintree_table")
    missing = [k for k in need if k not in d]
    if missing:
        raise ManoPickleError(f"{path}: missing MANO field(s) {missing}")
    v = np.asarray(d["v_template"], np.float64)
    V = v.shape[0]
    shapedirs = np.asarray(d["shapedirs"], np.float64)
    posedirs = np.asarray(d["posedirs"], np.float64) if "posedirs" in d else None
    jreg = np.asarray(d["J_regressor"], np.float64)
    weights = np.asarray(d["weights"], np.float64)
    faces = np.asarray(d["f"]).astype(np.int64)
    kin = np.asarray(d["kintree_table"]).astype(np.int64)
    checks = {
        "v_template": v.shape == (V, 3),
        "shapedirs": shapedirs.ndim == 3 and shapedirs.shape[:2] == (V, 3),
        "J_regressor": jreg.shape == (NUM_JOINTS, V),
        "weights": weights.shape == (V, NUM_JOINTS),
        "f": faces.ndim == 2 and faces.shape[1] == 3 and faces.min() >= 0 and faces.max() < V,
        "kintree_table": kin.shape == (2, NUM_JOINTS),
        "posedirs": posedirs is None or posedirs.shape == (V, 3, 9 * (NUM_JOINTS - 1)),
    }
    bad = [k for k, ok in checks.items() if not ok]
    if bad:
        raise ManoPickleError(f"{path}: unexpected shape for MANO field(s) {bad}")
    parents = kin[0].copy()
    parents[0] = -1  # stored as uint32(-1)
    if side is None:
        side = "left" if "LEFT" in path.name.upper() else "right"
    if V == 778:
        tips = MANO_TIP_IDS
    else:  # MANO-layout mesh of another resolution: farthest vertex of each last segment
        jpos = jreg @ v
        part = weights.argmax(axis=1)
        tips = []
        for j in (15, 3, 6, 12, 9):  # thumb, index, middle, ring, pinky
            ids = np.nonzero(part == j)[0]
            if len(ids) == 0:
                raise ManoPickleError(f"{path}: no vertex is skinned mostly to joint {j}")
            tips.append(ids[np.argmax(np.linalg.norm(v[ids] - jpos[j], axis=1))])
        tips = np.array(tips, dtype=np.int64)
    return HandTemplate(
        v_template=v,
        faces=faces,
        shapedirs=shapedirs[:, :, :10],
        posedirs=posedirs,
        j_regressor=jreg,
        weights=weights,
        parents=parents,
        tip_ids=tips,
        side=side,
    )

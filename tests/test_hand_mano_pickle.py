"""MANO pickles: a MANO-format file (chumpy-style objects) loads and runs; anything else is refused."""

from __future__ import annotations

import os
import pickle
import sys
import types
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp
import torch

from models.hand import HandModel, ManoPickleError, hand_model, load_mano_dict

V, J = 778, 16
MANO_PARENTS = [-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14]


class _FakeChumpy:
    """Registers a throwaway ``chumpy.ch`` module whose ``Ch`` pickles like chumpy's.

    chumpy's Ch.__getstate__ returns its __dict__ minus the weakref caches, so
    the pickle holds the global ``chumpy.ch.Ch`` plus a dict with the array in
    'x' and bookkeeping (a set, None, dicts, bools).
    """

    def __enter__(self):
        chumpy = types.ModuleType("chumpy")
        ch = types.ModuleType("chumpy.ch")

        class Ch:
            def __init__(self, x):
                self.x = np.asarray(x, np.float64)
                self._dirty_vars = {"x"}
                self._itr = None
                self._depends_on_deps = {}
                self._make_dense = False
                self._make_sparse = False
                self._parents = {}
                self._cache = {"r": None}

            def __getstate__(self):
                state = dict(self.__dict__)
                del state["_parents"], state["_cache"]
                return state

        Ch.__module__ = "chumpy.ch"
        Ch.__qualname__ = "Ch"
        ch.Ch = Ch
        chumpy.ch = ch
        self._saved = {k: sys.modules.get(k) for k in ("chumpy", "chumpy.ch")}
        sys.modules["chumpy"], sys.modules["chumpy.ch"] = chumpy, ch
        return Ch

    def __exit__(self, *exc):
        for k, v in self._saved.items():
            if v is None:
                sys.modules.pop(k, None)
            else:
                sys.modules[k] = v


def _fake_mano_dict(Ch, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    v = rng.normal(scale=0.03, size=(V, 3))
    dense_reg = np.zeros((J, V))
    for j in range(J):
        ids = rng.choice(V, 12, replace=False)
        dense_reg[j, ids] = rng.uniform(0.5, 1.0, 12)
    dense_reg /= dense_reg.sum(1, keepdims=True)
    weights = rng.uniform(size=(V, J)) ** 4
    weights /= weights.sum(1, keepdims=True)
    kintree = np.array([MANO_PARENTS, list(range(J))], dtype=np.int64)
    kintree[0, 0] = 4294967295  # MANO stores the root's parent as uint32(-1)
    return {
        "v_template": v,
        "f": rng.integers(0, V, size=(1538, 3)).astype(np.uint32),
        "shapedirs": Ch(rng.normal(scale=1e-3, size=(V, 3, 10))),
        "posedirs": rng.normal(scale=1e-3, size=(V, 3, 135)),
        "J_regressor": sp.csc_matrix(dense_reg),
        "weights": weights,
        "kintree_table": kintree.astype(np.uint32),
        "J": dense_reg @ v,
        "hands_components": rng.normal(size=(45, 45)),
        "hands_coeffs": rng.normal(size=(10, 45)),
        "hands_mean": rng.normal(size=45),
        "bs_style": "lbs",
        "bs_type": "lrotmin",
    }


@pytest.fixture(params=[0, 2], ids=["protocol0", "protocol2"])
def mano_file(tmp_path: Path, request):
    with _FakeChumpy() as Ch:
        data = _fake_mano_dict(Ch)
        path = tmp_path / "MANO_RIGHT.pkl"
        with open(path, "wb") as fh:
            # Python 2 era protocols: 0 goes through copy_reg._reconstructor, 2 through NEWOBJ
            pickle.dump(data, fh, protocol=request.param)
        plain = {k: (v.x if isinstance(v, Ch) else v) for k, v in data.items()}
    assert "chumpy" not in sys.modules  # loading must not need the module
    return path, plain


def test_mano_format_pickle_loads_without_chumpy(mano_file):
    path, plain = mano_file
    d = load_mano_dict(path)
    assert isinstance(d["shapedirs"], np.ndarray) and d["shapedirs"].shape == (V, 3, 10)
    np.testing.assert_array_equal(d["shapedirs"], plain["shapedirs"])
    np.testing.assert_allclose(d["J_regressor"], plain["J_regressor"].toarray())
    np.testing.assert_array_equal(d["v_template"], plain["v_template"])
    assert d["bs_style"] == "lbs"


def test_mano_model_runs_with_pose_blend_shapes(mano_file):
    path, plain = mano_file
    hand = HandModel.from_mano(path, dtype=torch.float64)
    assert hand.side == "right" and hand.num_vertices == V
    assert hand.parents == MANO_PARENTS
    assert hand.faces.dtype == torch.int64 and hand.faces.shape == (1538, 3)
    assert hand.tip_ids.tolist() == [744, 320, 443, 554, 671]
    zero = hand(betas=torch.zeros(1, 10, dtype=torch.float64))
    np.testing.assert_allclose(zero.vertices[0].numpy(), plain["v_template"], atol=1e-12)
    g = torch.Generator().manual_seed(0)
    betas = torch.randn(2, 10, generator=g, dtype=torch.float64)
    pose = 0.3 * torch.randn(2, 16, 3, generator=g, dtype=torch.float64)
    out = hand(betas, pose, torch.zeros(2, 3, dtype=torch.float64))
    assert out.vertices.shape == (2, V, 3) and torch.isfinite(out.vertices).all()
    # pose blend shapes are applied (and can be switched off)
    off = hand(betas, pose, pose_blendshapes=False)
    assert float((out.vertices - off.vertices).abs().max()) > 1e-5
    # rest joints come from the sparse regressor applied to the shaped template
    vs = plain["v_template"] + plain["shapedirs"] @ betas[0].numpy()
    np.testing.assert_allclose(hand.rest_joints(betas)[0].numpy(), plain["J_regressor"].toarray() @ vs, atol=1e-12)
    # a folder source and the left side (taken from the file name) work too
    left_path = path.with_name("MANO_LEFT.pkl")
    left_path.write_bytes(path.read_bytes())
    assert hand_model("left", source=path.parent).side == "left"
    assert hand_model("right", source=path.parent).num_vertices == V


class _Exploit:
    def __init__(self, target: Path):
        self.target = target

    def __reduce__(self):
        return (os.system, (f"touch {self.target}",))


def test_pickle_with_other_objects_is_refused(tmp_path: Path):
    marker = tmp_path / "pwned"
    path = tmp_path / "MANO_RIGHT.pkl"
    with open(path, "wb") as fh:
        pickle.dump({"v_template": np.zeros((V, 3)), "evil": _Exploit(marker)}, fh, protocol=2)
    with pytest.raises(ManoPickleError) as err:
        HandModel.from_mano(path)
    msg = str(err.value)
    assert str(path) in msg and "system" in msg  # names the file and the refused global
    assert not marker.exists()


@pytest.mark.parametrize("protocol", [0, 2, 4])
def test_refuses_arbitrary_callables_at_any_protocol(tmp_path: Path, protocol: int):
    path = tmp_path / "bad.pkl"

    class Eval:
        def __reduce__(self):
            return (eval, ("1 + 1",))

    with open(path, "wb") as fh:
        pickle.dump([Eval()], fh, protocol=protocol)
    with pytest.raises(ManoPickleError, match=r"(__builtin__|builtins)\.eval"):
        load_mano_dict(path)


def test_malformed_mano_files_give_clear_errors(tmp_path: Path):
    path = tmp_path / "MANO_RIGHT.pkl"
    with open(path, "wb") as fh:
        pickle.dump({"v_template": np.zeros((V, 3))}, fh, protocol=2)
    with pytest.raises(ManoPickleError, match="missing MANO field"):
        HandModel.from_mano(path)
    path.write_bytes(b"not a pickle")
    with pytest.raises(ManoPickleError, match="not a readable MANO pickle"):
        HandModel.from_mano(path)


def test_mirroring_a_mano_template_mirrors_pose_blend_shapes(mano_file):
    from models.hand import load_mano_template

    path, _ = mano_file
    template = load_mano_template(path)
    right = HandModel(template, dtype=torch.float64)
    left = HandModel(template.mirrored(), dtype=torch.float64)
    assert left.side == "left"
    g = torch.Generator().manual_seed(2)
    betas = torch.randn(2, 10, generator=g, dtype=torch.float64)
    pose = 0.5 * torch.randn(2, 16, 3, generator=g, dtype=torch.float64)
    m = torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64)
    r = right(betas, pose)
    l = left(betas, pose * -m)
    assert torch.allclose(l.vertices, r.vertices * m, atol=1e-10)


def test_legacy_module_names_of_the_official_files(tmp_path: Path):
    """The 2017 MANO files name numpy.core.multiarray and scipy.sparse.csc."""
    with _FakeChumpy() as Ch:
        raw = pickle.dumps(_fake_mano_dict(Ch), protocol=0)
    legacy = raw.replace(b"cnumpy._core.multiarray\n", b"cnumpy.core.multiarray\n")
    legacy = legacy.replace(b"cscipy.sparse._csc\n", b"cscipy.sparse.csc\n")
    assert b"numpy.core.multiarray" in legacy and b"scipy.sparse.csc\n" in legacy
    path = tmp_path / "MANO_LEFT.pkl"
    path.write_bytes(legacy)
    hand = HandModel.from_mano(path)
    assert hand.side == "left" and hand.num_vertices == V and hand.shapedirs.shape == (V, 3, 10)

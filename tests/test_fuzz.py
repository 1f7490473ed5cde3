"""Fuzz every file loader with hypothesis: random bytes and damaged copies of real files.

Each loader gets random bytes, truncations, single-byte changes and overwritten runs of a file it
wrote itself (or that a test here wrote in its format), and must either load it or fail with one of
the repo's clear errors: a ValueError (MotionFileError, ConfigError, ...), FileNotFoundError or
StoreError, with a one-line message that names the file. Never a bare zipfile.BadZipFile, EOFError,
KeyError, IndexError, SafetensorError, json.JSONDecodeError or UnicodeDecodeError (the last two are
ValueErrors, so they are refused by name). The human-format loaders never raise for a bad file: they
return a `Rejected` with a one-line reason. Runs are derandomised, so CI sees the same examples.
"""

import json
import shutil
from pathlib import Path

import jax
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from jaxschur.core.ckpt import load_checkpoint, save_checkpoint
from jaxschur.dataset import DatasetStore, build
from jaxschur.dataset.store import StoreError
from jaxschur.human import formats as F
from jaxschur.human.skeleton import HumanClip, Rejected, load_clip, save_clip
from jaxschur.robot.export import export_beyondmimic, export_g1csv
from jaxschur.robot.motion import Motion, import_motion, load_motion, save_motion
from jaxschur.robot.representation import Normalizer
from jaxschur.tokenizer.cli import load_tokens, save_tokens
from tests.helpers import spinning_qpos
from tests.test_dataset_store import fake_source
from tests.test_human_formats import LAFAN1, _bvh_motion, to_y_up, walk, write_bvh

FUZZ = settings(
    max_examples=40,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
CLEAR = (ValueError, FileNotFoundError, StoreError)
LEAKS = (json.JSONDecodeError, UnicodeDecodeError)  # ValueError subclasses that are not a clear error


# ----------------------------------------------------------------------------- real files


@pytest.fixture(scope="module")
def real(tmp_path_factory) -> Path:
    """One real file (or folder) per loader, written by the repo's own writers."""
    from jaxschur.envs.g1.tracking import observation_size
    from jaxschur.tracker import train as T
    from jaxschur.tracker.deploy import export_deploy
    from jaxschur.tracker.policy import TrackerPolicy, init_params, save_policy

    r = tmp_path_factory.mktemp("real")
    m = Motion.from_qpos(spinning_qpos(12), text="spins")
    save_motion(r / "motion.npz", m)
    export_g1csv(m, r / "motion.csv")
    export_beyondmimic(m, r / "bm.npz")
    np.save(r / "qpos.npy", m.qpos)
    save_clip(r / "human.npz", HumanClip(walk(20, 30.0).astype(np.float32), 30.0, ("walks",), clip_id="walk"))
    write_bvh(r / "walk.bvh", LAFAN1, _bvh_motion(LAFAN1, 40, 30.0), 30.0)
    (r / "hml" / "new_joints").mkdir(parents=True)
    (r / "hml" / "texts").mkdir()
    np.save(r / "hml" / "new_joints" / "000001.npy", to_y_up(walk(41, 20.0)).astype(np.float32))
    (r / "hml" / "texts" / "000001.txt").write_text("a man walks forward.#a/DET man/NOUN#0.0#0.0\n")
    j22 = walk(40, 30.0)
    np.savez(
        r / "joints.npz", joints=np.concatenate([j22, j22[:, 20:22]], axis=1).astype(np.float32), fps=np.float32(30)
    )
    save_tokens(r / "tokens.npz", ["a", "b"], [np.arange(5), np.arange(3)], ["train", "test"], 512, 4, "run")
    save_checkpoint(
        str(r / "ckpt"),
        {"enc": {"w": np.ones((3, 4), np.float32)}, "ids": np.arange(3)},
        config={"width": 4},
        step=7,
        extra_state={"data": 1},
    )
    Normalizer(np.zeros(5, np.float32), np.ones(5, np.float32)).save(r / "norm.npz")
    build(r / "store", fake_source(3), shard_frames=200)
    cfg = T.get_config("mu")
    O = observation_size(cfg.env)
    policy = TrackerPolicy(cfg, init_params(jax.random.PRNGKey(0), O, 23, cfg.network), O, 23)
    save_policy(r / "policy", policy)
    export_deploy(policy, r / "deploy", check=False)
    return r


def _damaged(data: bytes):
    """Random bytes, a truncation, a changed byte, or an overwritten run of `data`."""
    n = len(data)

    def change(i, b):
        return data[:i] + bytes([data[i] ^ b]) + data[i + 1 :]

    def splice(i, run):
        return data[:i] + run + data[i + len(run) :]

    return st.one_of(
        st.binary(max_size=600),
        st.integers(0, n - 1).map(lambda k: data[:k]),
        st.tuples(st.integers(0, n - 1), st.integers(1, 255)).map(lambda t: change(*t)),
        st.tuples(st.integers(0, n - 1), st.binary(min_size=1, max_size=24)).map(lambda t: splice(*t)),
    )


def _expect_clear(load, path: Path):
    """Run the loader: its result, or None after a clear one-line error naming `path`."""
    try:
        return load(path)
    except CLEAR as e:
        msg = str(e)
        assert not isinstance(e, LEAKS), f"{type(e).__name__} leaked: {msg}"
        assert "\n" not in msg, f"multi-line message: {msg!r}"
        assert path.name in msg, f"message does not name {path.name}: {msg!r}"
        return None


# ----------------------------------------------------------------------------- single files

FILES = {  # name: (real file, loader)
    "motion npz": ("motion.npz", load_motion),
    "g1 csv": ("motion.csv", lambda p: import_motion(p, "g1csv")),
    "qpos npy": ("qpos.npy", lambda p: import_motion(p, "qpos")),
    "beyondmimic npz": ("bm.npz", lambda p: import_motion(p, "beyondmimic")),
    "token file": ("tokens.npz", load_tokens),
    "normalizer": ("norm.npz", Normalizer.load),
    "human clip npz": ("human.npz", load_clip),
}


@pytest.mark.filterwarnings("ignore:loadtxt")
@pytest.mark.parametrize("name", list(FILES))
@FUZZ
@given(data=st.data())
def test_file_loaders_fail_clearly(real, tmp_path, name, data):
    fname, load = FILES[name]
    blob = data.draw(_damaged((real / fname).read_bytes()))
    path = tmp_path / fname
    path.write_bytes(blob)
    _expect_clear(load, path)


HUMAN = {  # name: (real file relative to the fixture, loader returning clips or Rejected)
    "bvh": ("walk.bvh", lambda p: [F.load_bvh(p)]),
    "humanml3d npy": ("hml/new_joints/000001.npy", lambda p: list(F.load_humanml3d(p))),
    "joints npz": ("joints.npz", lambda p: [F.load_joints(p, joint_map="smpl_24")]),
}


def test_real_human_files_load(real):
    for fname, load in HUMAN.values():
        assert all(isinstance(c, HumanClip) for c in load(real / fname)), fname


@pytest.mark.parametrize("name", list(HUMAN))
@FUZZ
@given(data=st.data())
def test_human_loaders_reject_clearly(real, tmp_path, name, data):
    rel, load = HUMAN[name]
    blob = data.draw(_damaged((real / rel).read_bytes()))
    path = tmp_path / rel
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(blob)
    for item in load(path):  # never raises for a bad file
        assert isinstance(item, (HumanClip, Rejected))
        if isinstance(item, Rejected):
            assert item.reason and "\n" not in item.reason, item.reason


# ----------------------------------------------------------------------------- folders


def _open_store(d: Path):
    with DatasetStore.open(d) as store:
        return store.info()


def _load_policy(d: Path):
    from jaxschur.tracker.policy import load_policy

    return load_policy(d)


def _load_deploy(d: Path):
    from jaxschur.tracker.deploy import DeployPolicy

    return DeployPolicy.load(d)


FOLDERS = {  # name: (real folder, file damaged in it, loader of the folder)
    "checkpoint params": ("ckpt", "params.safetensors", lambda d: load_checkpoint(str(d))),
    "checkpoint config": ("ckpt", "config.json", lambda d: load_checkpoint(str(d))),
    "store manifest": ("store", "manifest.json", _open_store),
    "store clips log": ("store", "clips.jsonl", _open_store),
    "policy params": ("policy", "params.safetensors", _load_policy),
    "policy config": ("policy", "config.json", _load_policy),
    "deploy weights": ("deploy", "policy.npz", _load_deploy),
    "deploy layout": ("deploy", "policy.json", _load_deploy),
}


@pytest.mark.parametrize("name", list(FOLDERS))
@FUZZ
@given(data=st.data())
def test_folder_loaders_fail_clearly(real, tmp_path, name, data):
    folder, fname, load = FOLDERS[name]
    blob = data.draw(_damaged((real / folder / fname).read_bytes()))
    d = tmp_path / folder
    if not d.exists():
        shutil.copytree(real / folder, d)
    (d / fname).write_bytes(blob)
    _expect_clear(load, d)


def test_missing_files_fail_clearly(real, tmp_path):
    for fname, load in FILES.values():
        with pytest.raises(CLEAR, match="nothing"):
            load(tmp_path / "nothing" / fname)
    d = tmp_path / "ckpt"
    shutil.copytree(real / "ckpt", d)
    (d / "params.safetensors").unlink()
    with pytest.raises(FileNotFoundError, match="params.safetensors"):
        load_checkpoint(str(d))

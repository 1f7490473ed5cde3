"""Table II's run directories: a model is reused only while the data it was trained on is unchanged."""

from experiments import ablations as A
from jaxschur.dataset import DatasetStore, build
from jaxschur.robot.motion import Motion
from tests.helpers import spinning_qpos
from tests.test_dataset_store import fake_source

SPEC = A.PRESETS["tiny"]


def test_run_dirs_follow_the_stream_they_train_on(tmp_path):
    d, out = tmp_path / "ds", tmp_path / "runs"
    build(d, fake_source(3), shard_frames=200)
    with DatasetStore.open(d, write=True) as store:
        ids = [r.id for r in store.clips()]
        store.add_robot([(c, Motion.from_qpos(spinning_qpos(store.record(c).num_frames))) for c in ids[:2]])

    def dirs():
        return {s: A.tokenizer_run_dir(SPEC, s, str(d), out) for s in ("ours", "human_route", "data_20")} | {
            "mdm": A.mdm_run_dir(SPEC, str(d), out)
        }

    before = dirs()
    assert before == dirs()  # deterministic: a finished run is found again
    assert len(set(before.values())) == 4  # layouts, fractions and models never share a directory
    with DatasetStore.open(d, write=True) as store:  # the robot stream grows (a later `data retarget`)
        store.add_robot([(ids[2], Motion.from_qpos(spinning_qpos(store.record(ids[2]).num_frames)))])
    after = dirs()
    for s in ("ours", "data_20", "mdm"):  # trained on the robot stream: retrained
        assert after[s] != before[s], s
    assert after["human_route"] == before["human_route"]  # its tokenizer reads the human stream only

"""--resume semantics without Ray: the stored definition, what may change, what is refused
(by the real entry point, before anything is started or written), run.json's lineage, and
checkpoints written by earlier code (kept as fixtures)."""

import dataclasses
import gzip
import hashlib
import json
import shutil
from pathlib import Path

import pytest

from aec_dist import launch
from aec_dist.config import LEGACY_VALUES, OPERATIONAL, Config
from aec_dist.learner import checkpoint
from aec_dist.learner.trainer import Trainer
from aec_dist.run import record, resume
from aec_dist.run.resume import ResumeError

FIXTURES = Path(__file__).parents[2] / "fixtures"
TODAY_FIXTURE = "checkpoint-9229e20.pt.gz"
"""Written by the code of 9229e20 (the release before continuations kept their definition)."""
OLD_FIXTURE = "checkpoint-4bc05b3.pt.gz"
"""Written by the code of 4bc05b3, before lr_schedule, ema_decay and the large test existed."""
ADDED_SINCE_TODAY_FIXTURE_WITH_OLD_BEHAVIOUR_DEFAULT: set[str] = {"network"}  # "spec": the one network before
"""Fields added after TODAY_FIXTURE whose default reproduces the behaviour before them (the
others go in config.LEGACY_VALUES)."""


def fixture(name: str, folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    with gzip.open(FIXTURES / name) as src, open(folder / checkpoint.FILE_NAME, "wb") as out:
        shutil.copyfileobj(src, out)
    return folder


@pytest.fixture(scope="module")
def run_a(tmp_path_factory) -> Path:
    """A trained run's folder: a checkpoint (3 episodes of the single-process trainer), its run.json."""
    folder = tmp_path_factory.mktemp("runs") / "a"
    config = Config(seed=3, reward="old", ema_decay=0.9, lr_schedule="constant", batch_size=20, buffer_size=100,
                    eval_stimuli=1, eval_large_stimuli=1, episodes=3, run_dir=str(folder))
    trainer = Trainer(config)
    try:
        for _ in range(3):
            trainer.train_episode()
        ckpt = trainer.checkpoint()
        ckpt.run_id = "run-a"  # as the distributed run that wrote run.json would have
        checkpoint.save(ckpt, folder / checkpoint.FILE_NAME)
    finally:
        trainer.close()
    record.write_run_json(config, "run-a", None, "fp32", "python -m aec_dist.launch ...")
    return folder


def sums(folder: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir()) if p.is_file()}


def test_a_continuation_takes_the_stored_definition_and_the_operational_fields_typed(run_a):
    c = resume.plan({"resume": str(run_a), "episodes": 9, "workers": 3, "seed": 3}, [])
    stored = checkpoint.load(run_a).config
    assert (c.config.reward, c.config.ema_decay, c.config.lr_schedule, c.config.seed) == ("old", 0.9, "constant", 3)
    assert {f.name: getattr(c.config, f.name) for f in dataclasses.fields(Config) if f.name not in OPERATIONAL} == {
        f.name: getattr(stored, f.name) for f in dataclasses.fields(Config) if f.name not in OPERATIONAL}
    assert (c.config.episodes, c.config.workers) == (9, 3)
    assert c.config.run_dir == str(run_a.resolve())  # in place by default
    assert c.changed == {"episodes": [3, 9], "workers": [2, 3]} and c.overrides == {}


def test_a_path_typed_relative_is_the_stored_absolute_one(run_a, tmp_path, monkeypatch):
    folder = tmp_path / "images"
    folder.mkdir()
    ckpt = checkpoint.load(run_a)
    ckpt.config = ckpt.config.replace(stimuli=str(folder))
    monkeypatch.chdir(tmp_path)
    c = resume.merge(ckpt, str(run_a), {"resume": str(run_a), "stimuli": "images", "episodes": 5}, {})
    assert c.config.stimuli == str(folder)


@pytest.mark.parametrize("typed,overrides,message", [
    ({"seed": 2}, [], "--seed 2 differs from the run's 3 ({a} continues the run it was written by): change it with "
                      "--override seed=2 (recorded in the run), or start a new run"),
    ({"reward": "new"}, [], "--reward 'new' differs from the run's 'old'"),
    ({"lr_schedule": "cosine"}, [], "--lr-schedule 'cosine' differs"),
    ({"episodes": 3}, [], "{a} is at 3 episodes already, the run's budget is 3: give --episodes N with N > 3"),
    ({"episodes": None}, [], "the run's budget is 3"),  # not typed: the stored budget
    ({"seed": 4}, ["seed=5"], "--seed 4 and --override seed=5 disagree"),
    ({}, ["seed"], "--override takes FIELD=VALUE"),
    ({}, ["workers=3"], "--override workers: --workers may be given anew"),
    ({}, ["nosuch=1"], "'nosuch' is not a config field"),
    ({}, ["epsilon=2"], "epsilon must be in [0, 1]"),
])
def test_a_continuation_that_changes_the_definition_is_refused(run_a, typed, overrides, message):
    typed = {k: v for k, v in {"resume": str(run_a), "episodes": 9, **typed}.items() if v is not None}
    with pytest.raises(ResumeError) as e:
        resume.plan(typed, overrides)
    assert message.format(a=run_a) in str(e.value)


def test_an_override_changes_the_definition_and_is_recorded(run_a):
    c = resume.plan({"resume": str(run_a), "episodes": 9, "reward": "new"}, ["reward=new", "perturb=4:vergence_gain=2"])
    assert (c.config.reward, c.config.perturb) == ("new", "4:vergence_gain=2")
    assert c.overrides == {"reward": ["old", "new"], "perturb": ["", "4:vergence_gain=2"]}
    assert any("--override" in line and "reward 'old' -> 'new'" in line for line in c.notes("fp32"))


@pytest.mark.parametrize("argv,message", [
    (["--seed", "2"], "--seed 2 differs from the run's 3"),
    ([], "is at 3 episodes already"),
    (["--run-dir", "B"], "B holds another run's checkpoint"),
    (["--run-dir", "C"], "C holds another run's logs"),
    (["--storage", "file://A"], "overlaps --run-dir"),
    (["--storage", "A/copy"], "overlaps --run-dir"),
    (["--override", "seed"], "--override takes FIELD=VALUE"),
])
def test_refusals_exit_2_with_one_line_and_change_nothing(run_a, tmp_path, monkeypatch, capsys, argv, message):
    """Through the real entry point: exit 2 before Ray, a lock or a token; one line on
    stderr; every file of the run continued and of the run in the way unchanged."""
    other = fixture(TODAY_FIXTURE, tmp_path / "B")
    logs = tmp_path / "C"
    logs.mkdir()
    record.write_run_json(Config(run_dir=str(logs)), "run-c", None, "fp32")
    before = {d: sums(d) for d in (run_a, other, logs)}
    monkeypatch.chdir(tmp_path)
    argv = [a.replace("A", str(run_a)) if a.startswith(("file://A", "A/")) else a for a in argv]
    code = launch.main(["--resume", str(run_a), *(["--episodes", "9"] if argv else []), *argv])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and message in err, err
    assert {d: sums(d) for d in (run_a, other, logs)} == before
    assert not (run_a / "grpc_token").exists() and not (run_a / ".launch.lock").exists()


def test_override_without_resume_is_refused(capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert launch.main(["--override", "seed=2"]) == 2
    assert "--override changes a continued run's definition: it goes with --resume" in capsys.readouterr().err


def test_a_continuation_into_a_new_folder_of_the_same_run_is_allowed(run_a, tmp_path):
    """A continuation into D that wrote its run.json but no checkpoint yet (interrupted early)
    may be started again there; run.json keeps the definition and appends the record."""
    first = resume.plan({"resume": str(run_a), "episodes": 9, "run_dir": str(tmp_path / "D")}, ["epsilon=0.1"])
    first.command = "python -m aec_dist.launch --resume a --run-dir D --override epsilon=0.1"
    (tmp_path / "D").mkdir()
    record.write_run_json(first.config, "run-d", first, "fp32")
    again = resume.plan({"resume": str(run_a), "episodes": 9, "run_dir": str(tmp_path / "D")}, ["epsilon=0.1"])
    run = json.loads((tmp_path / "D" / "run.json").read_text())
    assert run["run_id"] == "run-a" and run["config"]["epsilon"] == 0.05 and run["config"]["reward"] == "old"
    (entry,) = run["continuations"]
    assert entry["run_id"] == "run-d" and entry["continued_run"] == "run-a"
    assert entry["overrides"] == {"epsilon": [0.05, 0.1]} and entry["episodes"] == 3 == entry["version"]
    assert entry["command"].startswith("python -m aec_dist.launch --resume a") and entry["cpu"] and entry["commit"]
    assert record.current_config(run)["epsilon"] == 0.1 == again.config.epsilon


def test_in_place_continuations_append_to_run_json(run_a, tmp_path):
    folder = tmp_path / "E"
    shutil.copytree(run_a, folder)
    for n in (1, 2):
        c = resume.plan({"resume": str(folder), "episodes": 3 + n}, [])
        record.write_run_json(c.config, f"cont-{n}", c, "fp32")
    run = json.loads((folder / "run.json").read_text())
    assert run["run_id"] == "run-a" and [r["run_id"] for r in run["continuations"]] == ["cont-1", "cont-2"]
    assert run["config"]["episodes"] == 3 and record.current_config(run)["episodes"] == 5


def test_the_checkpoint_of_9229e20_resumes_with_its_stored_values(tmp_path):
    folder = fixture(TODAY_FIXTURE, tmp_path / "old")
    ckpt = checkpoint.load(folder)
    stored = torch_payload(folder)["config"]
    assert ckpt.filled == [] or set(ckpt.filled) <= set(LEGACY_VALUES) | ADDED_SINCE_TODAY_FIXTURE_WITH_OLD_BEHAVIOUR_DEFAULT
    c = resume.plan({"resume": str(folder), "episodes": 8}, [])
    assert {k: v for k, v in c.config.persistable().items() if k in stored and k not in OPERATIONAL} == {
        k: v for k, v in stored.items() if k not in OPERATIONAL}
    assert (c.config.reward, c.config.ema_decay, c.config.lr_schedule, c.config.seed) == ("old", 0.99, "constant", 3)


def test_every_field_added_since_the_kept_fixture_says_what_an_old_checkpoint_gets(tmp_path):
    """A new Config field must be listed: in LEGACY_VALUES (its default is not the behaviour
    before it), or above (its default is). So a continuation of an older run never silently
    takes a changed behaviour."""
    stored = set(torch_payload(fixture(TODAY_FIXTURE, tmp_path / "old"))["config"])
    added = {f.name for f in dataclasses.fields(Config)} - stored
    assert added <= set(LEGACY_VALUES) | ADDED_SINCE_TODAY_FIXTURE_WITH_OLD_BEHAVIOUR_DEFAULT, added


def test_a_checkpoint_from_before_the_steadiness_knobs_gets_their_old_behaviour(tmp_path, capsys):
    """4bc05b3 stored no lr_schedule, ema_decay, eval_raw or large test: a continuation runs
    as that code did (constant rate, no averaging), not with today's defaults, and says so."""
    folder = fixture(OLD_FIXTURE, tmp_path / "old")
    ckpt = checkpoint.load(folder)
    assert {"lr_schedule", "ema_decay", "eval_raw", "eval_large_every", "eval_large_stimuli"} <= set(ckpt.filled)
    c = resume.plan({"resume": str(folder), "episodes": 8}, [])
    assert (c.config.lr_schedule, c.config.ema_decay, c.config.eval_raw) == ("constant", 0.0, True)
    assert (c.config.eval_large_every, c.config.eval_large_stimuli, c.config.reward) == (2500, 100, "old")
    (note,) = c.notes("fp32")
    assert note.startswith(f"note: {folder} was written before ") and "lr_schedule='constant'" in note


def test_the_resume_table_in_operations_md_is_current():
    text = (Path(__file__).parents[3] / "docs" / "operations.md").read_text()
    assert resume.markdown() in text, "regenerate: python -m aec_dist.run.resume"


def torch_payload(folder: Path) -> dict:
    import torch

    return torch.load(folder / checkpoint.FILE_NAME, weights_only=True)


def test_a_stored_storage_uri_with_redacted_options_must_be_given_again(run_a):
    ckpt = checkpoint.load(run_a)
    ckpt.config = ckpt.config.replace(storage="s3://b/x?role_arn=<redacted>")
    with pytest.raises(ResumeError, match="stored with options redacted .* give --storage again"):
        resume.merge(ckpt, str(run_a), {"resume": str(run_a), "episodes": 9}, {})
    again = resume.merge(ckpt, str(run_a), {"resume": str(run_a), "episodes": 9, "storage": "s3://b/x?role_arn=r"}, {})
    assert again.config.storage == "s3://b/x?role_arn=r"

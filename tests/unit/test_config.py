"""The one configuration dataclass: docs, generated flags, files, validation."""

import dataclasses
import json

import pytest

from aec_dist.config import Config, ConfigError
from aec_dist.flags import build_parser, config_from_args, field_docs


def parse(argv):
    parser = build_parser("t", "test")
    return config_from_args(parser.parse_args(argv), parser)


def test_every_field_has_a_one_line_docstring_and_a_flag():
    docs = field_docs()
    parser = build_parser("t", "test")
    flags = {a.dest for a in parser._actions}
    for f in dataclasses.fields(Config):
        assert docs.get(f.name), f"{f.name} has no docstring"
        assert "\n" not in docs[f.name]
        assert f.name in flags


def test_flags_override_defaults_and_types_are_parsed():
    cfg = parse(["--workers", "3", "--reward", "old", "--epsilon", "0.1", "--no-tensorboard"])
    assert (cfg.workers, cfg.reward, cfg.epsilon, cfg.tensorboard) == (3, "old", 0.1, False)
    assert parse([]) == Config()


def test_config_file_then_flags(tmp_path):
    path = tmp_path / "c.json"
    path.write_text(json.dumps({"workers": 4, "seed": 9}))
    cfg = parse(["--config", str(path), "--seed", "5"])
    assert (cfg.workers, cfg.seed) == (4, 5)
    toml = tmp_path / "c.toml"
    toml.write_text('reward = "old"\nepisodes = 20\n')
    assert Config.from_file(toml).episodes == 20


@pytest.mark.parametrize("content,message", [
    ('{"wokers": 2}', "unknown field"),
    ("{not json", "not valid"),
    ('{"workers": 0}', "workers must be > 0"),
    ('[1, 2]', "table of field values"),
])
def test_bad_config_file(tmp_path, content, message):
    path = tmp_path / "c.json"
    path.write_text(content)
    with pytest.raises(ConfigError, match=message):
        Config.from_file(path)


def test_bad_flags_exit_with_a_clear_message(capsys):
    with pytest.raises(SystemExit) as e:
        parse(["--workers", "-1"])
    assert e.value.code == 2
    assert "workers must be > 0" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        parse(["--reward", "bad"])
    with pytest.raises(SystemExit):
        parse(["--config", "/does/not/exist.json"])
    assert "cannot read config file" in capsys.readouterr().err


def test_help_is_grouped_by_the_dataclass_sections():
    from aec_dist.flags import field_groups

    groups = field_groups()
    assert groups["seed"] == "run" and groups["reward"].startswith("learning") and groups["workers"].startswith(
        "distributed") and groups["grpc_address"] == "observability"
    assert set(groups) == {f.name for f in dataclasses.fields(Config)}  # every field in a section
    text = build_parser("t", "test").format_help()
    sections = [line[:-1] for line in text.splitlines() if line.endswith(":") and not line.startswith(" ")]
    assert sections[:7] == ["options", "run", "simulator (SPEC §2-§4)", "learning (SPEC §6-§7)",
                            "evaluation (SPEC §9)", "distributed (SPEC §8)", "observability"], sections
    assert text.index("\n  --workers") > text.index("distributed (SPEC §8):") > text.index("\n  --reward")


@pytest.mark.parametrize("script,words", [("aec-launch", ["distributed (SPEC §8):", "--workers"]),
                                          ("aec-status", ["--address"]), ("aec-evaluate", ["--out"])])
def test_console_scripts_run_the_entry_points(script, words):
    import subprocess
    import sys
    from pathlib import Path

    path = Path(sys.executable).parent / script
    assert path.is_file(), f"{script} is not installed beside {sys.executable} (pip install -e .)"
    out = subprocess.run([str(path), "--help"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and all(w in out.stdout for w in words), out.stdout + out.stderr


def test_a_learner_device_outside_learner_mode_is_refused():
    with pytest.raises(ConfigError, match="learner_device 'cuda' is for --mode learner"):
        Config(learner_device="cuda")
    assert Config(mode="learner", learner_device="cuda").learner_device == "cuda"


@pytest.mark.parametrize("values,message", [
    ({"ema_decay": 1.0}, "ema_decay must be in"),
    ({"ema_decay": -0.1}, "ema_decay must be in"),
    ({"lr_decay_episodes": 0}, "lr_decay_episodes must be > 0"),
    ({"lr_final": 1.5}, "lr_final must be in"),
    ({"lr_final": 0.0}, "lr_final must be > 0"),
    ({"huber_delta": 0.0}, "huber_delta must be > 0"),
    ({"critic_clip": -1.0}, "critic_clip must be >= 0"),
    ({"eval_large_stimuli": 10}, "eval_large_stimuli"),
    ({"cpus_per_worker": 1.5}, "cpus_per_worker must be in"),
    ({"cpus_per_worker": 0.00001}, "cpus_per_worker must be in"),
    ({"episodes_per_texture": 0}, "episodes_per_texture must be > 0"),
])
def test_the_steadiness_and_replay_fields_are_checked(values, message):
    with pytest.raises(ConfigError, match=message):
        Config(**values)


def test_fractional_workers_ask_for_what_fits():
    from aec_dist.config import worker_cpus

    assert worker_cpus(1 / 6) == 0.1666 and 12 * worker_cpus(1 / 6) <= 2  # the paper's 12 workers on 2 cores
    assert worker_cpus(1.0) == 1.0 and worker_cpus(0.5) == 0.5


def test_the_configuration_page_is_generated_from_the_current_dataclass():
    from pathlib import Path

    from aec_dist.flags import markdown

    page = Path(__file__).resolve().parents[2] / "docs" / "configuration.md"
    assert page.read_text() == markdown(), "docs/configuration.md is stale: python -m aec_dist.flags > " \
                                           "docs/configuration.md"


def test_storage_uris_are_persisted_with_every_unknown_option_redacted():
    from aec_dist.redaction import redacted_uri

    cfg = Config(storage="s3://b/runs/x?endpoint_override=10.0.0.5:9000&scheme=http&role_arn=arn:aws:iam::1:role/r")
    stored = cfg.persistable()["storage"]
    assert stored == "s3://b/runs/x?endpoint_override=10.0.0.5:9000&scheme=http&role_arn=<redacted>"
    assert redacted_uri("/mnt/runs/x") == "/mnt/runs/x" and redacted_uri("gs://b/p") == "gs://b/p"
    assert redacted_uri("s3://key:secret@b/p") == "s3://<redacted>@b/p"
    assert cfg.storage.endswith("role/r")  # the live value is the user's

"""The one configuration of a run: every knob, its default and its one-line meaning.

The command-line flags of every entry point are generated from this dataclass (flags.py:
the field's docstring is the flag's help), so nothing is kept twice. Values are checked
when a Config is built, so a bad flag, config file or checkpoint fails at start-up
with the field's name, never mid-run.
"""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from aec_dist.redaction import redacted_uri

MAX_WORKERS = 10_000
"""The most workers a run may be resized to."""

OPERATIONAL = frozenset({
    "episodes", "run_dir", "resume", "torch_threads", "update_impl", "eval_every", "eval_large_every", "eval_raw",
    "workers", "cpus_per_worker", "learner_device", "address", "max_staleness", "wait_for_nodes",
    "placement_timeout_s", "shards", "wire", "max_gradient", "checkpoint_every", "storage", "storage_sync_s",
    "grpc_address", "grpc_token", "grpc_token_file", "grpc_read_token", "grpc_tls_cert", "grpc_tls_key", "log_every",
    "tensorboard"})
"""The fields a continuation (--resume) may give anew: where, how fast and how long the run is carried out
and watched, not what it learns (the same arithmetic: shards and the update implementations are equal to the
bit, tested). Every other field is the run's definition: restored from the checkpoint, and refused when typed
with another value (docs/operations.md)."""

LEGACY_VALUES: dict[str, Any] = {
    "lr_schedule": "constant",  # introduced so in 1f5a76a; cosine since 3bbdd88
    "ema_decay": 0.0,  # 1f5a76a; 0.999 since 93988aa
    "eval_raw": True,  # 1f5a76a; False since 93988aa
    "eval_large_every": 2500,  # 1f5a76a; 0 since 07ae86e
}
"""What a checkpoint written before a field existed gets for it: the field's default when it was
introduced (`git log -p aec_dist/config.py`), which reproduced the behaviour before it, where today's
default differs. Every other field's default is still its introduction's. A field added from now on
whose default is not the old behaviour goes here (tests/unit/learner/test_checkpoint.py checks
every field missing from the oldest kept fixture is accounted for)."""


class ConfigError(ValueError):
    """A configuration value is out of range or of the wrong kind."""


@dataclass(frozen=True)
class Config:
    # --- run ---
    seed: int = 1
    """Seed of everything random: weights, episodes, stimuli crops, exploration."""
    episodes: int = 10_000
    """Training episodes in total (over all workers); 0 runs until stopped."""
    run_dir: str = "runs/default"
    """Directory for logs, checkpoints and the gRPC token of this run."""

    # --- simulator (SPEC §2-§4) ---
    stimuli: str = ""
    """Images on the screen: a folder, builtin ("": 5 photos), skimage (12), procedural (1/f textures), or a mixture a+b:2."""
    screen_distance_min: float = 0.5
    """Nearest screen distance in metres."""
    screen_distance_max: float = 5.0
    """Farthest screen distance in metres."""
    screen_speed_max: float = 4.0
    """Largest screen angular speed in px/iteration."""
    screen_width_deg: float = 50.0
    """Angular width of the (square) screen; constant at every distance so textures never alias."""
    pan_tilt_range_deg: float = 20.0
    """Pan and tilt are clipped to +-this many degrees (paper: 10, too small for its own screen motion)."""
    vergence_max_deg: float = 20.0
    """Vergence is clipped to [0, this] degrees."""
    episode_length: int = 10
    """Iterations per episode."""
    texture_size: int = 1024
    """Side of the square screen texture in texels (well above the pixel footprint, see simulator docs)."""
    episodes_per_texture: int = 4
    """Training episodes per texture crop, each with the screen a quarter turn further (1: a new crop each, as the authors')."""
    perturb: str = ""
    """Perturbations "EPISODE:field=value,...;..." (e.g. "5000:vergence_gain=1.5,right_blur=1"): see sim/perturb.py."""

    # --- learning (SPEC §6-§7) ---
    network: str = "spec"
    """The networks by name (learner/networks.py NETWORKS): spec (SPEC §6), deeper (one more hidden layer; autograd)."""
    reward: Literal["new", "old"] = "new"
    """Intrinsic reward: "new" = C*(l_t - l_t+1) (improvement), "old" = -C*l_t+1."""
    reward_scale: float = 600.0
    """Reward scaling factor C."""
    epsilon: float = 0.05
    """Exploration: probability of a uniformly random action, drawn per joint."""
    ae_lr: float = 5e-4
    """Adam learning rate of the autoencoders."""
    critic_lr: float = 5e-4
    """Adam learning rate of the critics."""
    buffer_size: int = 1000
    """Replay buffer capacity in transitions (per simulator worker)."""
    batch_size: int = 200
    """Transitions per update, sampled uniformly from the buffer."""
    huber_delta: float = 1.0
    """Threshold of the critics' Huber loss, in reward units (the authors' code: 0.5)."""
    critic_clip: float = 0.0
    """Clip each critic's gradient to this L2 norm before it is applied (0: no clipping)."""
    lr_schedule: Literal["constant", "cosine", "linear"] = "cosine"
    """Learning rates over the updates: constant (the paper), or decaying to lr_final x the start (docs/results.md)."""
    lr_final: float = 0.1
    """With a decaying lr_schedule: the final learning rates as a fraction of ae_lr and critic_lr."""
    lr_decay_episodes: int = 5000
    """With a decaying lr_schedule: updates until lr_final, held after (any --episodes, 0 and resumes included)."""
    ema_decay: float = 0.999
    """Polyak averaging for the tested (greedy) policy: avg = d*avg + (1-d)*weights per update (0: off); acting stays raw."""
    precision: Literal["auto", "fp32", "bf16"] = "auto"
    """Autoencoder gradient arithmetic: auto = bf16 where the CPU has native bf16 (AMX, AVX512-BF16), else fp32."""
    update_impl: Literal["auto", "fused", "autograd"] = "auto"
    """Gradient code: fused = the hand-written GEMM kernel (the SPEC network only), autograd = torch autograd on networks.py (any network); auto = fused where it applies."""  # noqa: E501
    torch_threads: int = 1
    """Torch intra-op threads per process (each Ray worker asks for one CPU)."""

    # --- evaluation (SPEC §9) ---
    eval_every: int = 1000
    """Run the SPEC §9 test error every this many episodes (0: only at the end; its cost: docs/evaluation.md)."""
    eval_distance: float = 2.0
    """Screen distance of all evaluations, metres."""
    eval_stimuli: int = 20
    """Test stimuli of the periodic test (each from the paper's 16 start errors per joint)."""
    eval_large_every: int = 0
    """Every this many episodes, and at the end, the test runs on eval_large_stimuli stimuli (0: only at the end)."""
    eval_large_stimuli: int = 100
    """Test stimuli of the large test (its first eval_stimuli give that test's periodic value too)."""
    eval_raw: bool = False
    """With ema_decay: test the raw weights too, beside the averaged ones (a second test each time: twice the cost)."""

    # --- distributed (SPEC §8) ---
    workers: int = 2
    """Simulator worker actors, cpus_per_worker CPUs each."""
    cpus_per_worker: float = 1.0
    """CPUs each worker reserves; below 1 workers share cores (e.g. 0.1666: the paper's 12 workers on 2 cores)."""
    mode: Literal["gradients", "learner"] = "gradients"
    """gradients: workers push gradients (the paper); learner: workers push episodes, the server computes each update."""
    learner_device: Literal["auto", "cpu", "cuda"] = "auto"
    """Learner mode's torch device: auto = cuda where the launcher's node has a GPU torch can use (then reserved), else cpu."""
    address: str = ""
    """Ray cluster address; empty joins a running local cluster if any, else starts an embedded one; "local": embedded."""
    max_staleness: int = -1
    """Drop gradients computed on weights older than this many versions; -1: 3*workers+8, following a resize."""
    wait_for_nodes: bool = False
    """With more workers than free CPUs, wait placement_timeout_s for nodes to join (autoscaling) instead of refusing."""
    placement_timeout_s: float = 60.0
    """Seconds to wait for the workers' CPUs to be reserved (at start and on a resize)."""
    shards: int = 1
    """Parameter-server shards (gradients mode): >1 splits the weights and Adam over this many actors (1..7 parts)."""
    wire: Literal["fp32", "bf16"] = "fp32"
    """Gradient encoding on the way to the server: bf16 halves the 4.5 MB of each push (rounded to nearest)."""
    max_gradient: float = 1e6
    """Pushes with a gradient entry larger than this in magnitude are dropped (real ones stay below ~10)."""
    checkpoint_every: int = 500
    """Write a checkpoint every this many applied updates (and always at exit)."""
    resume: str = ""
    """Checkpoint file, run directory or storage URI to continue from, with its versions and counters."""
    storage: str = ""
    """Durable copy of the run (path, s3://..., gs://...): checkpoints as written, logs every storage_sync_s."""
    storage_sync_s: float = 30.0
    """Seconds between copies of the logs to --storage."""

    # --- observability ---
    grpc_address: str = "127.0.0.1:50051"
    """host:port of the gRPC status service."""
    grpc_token: str = ""
    """Bearer token for control RPCs (visible in `ps`: prefer --grpc-token-file or AEC_GRPC_TOKEN); empty: generated."""
    grpc_token_file: str = ""
    """File holding the bearer token for control RPCs (else AEC_GRPC_TOKEN, else --grpc-token, else generated)."""
    grpc_read_token: bool = False
    """Require the token for reads too (on by default for a non-loopback --grpc-address); open reads hide paths, URIs."""
    grpc_tls_cert: str = ""
    """PEM certificate chain: serve gRPC over TLS (with grpc_tls_key); clients: python -m aec_dist.status --tls-ca."""
    grpc_tls_key: str = ""
    """PEM private key of grpc_tls_cert."""
    log_every: int = 10
    """Print progress every this many seconds."""
    tensorboard: bool = True
    """Also write TensorBoard event files (the JSONL log is the source of truth)."""

    def __post_init__(self) -> None:
        _check_types(self)
        positive = ["screen_distance_min", "screen_width_deg", "pan_tilt_range_deg",
                    "vergence_max_deg", "episode_length", "ae_lr", "critic_lr",
                    "buffer_size", "batch_size", "torch_threads", "eval_distance",
                    "eval_stimuli", "workers", "checkpoint_every", "reward_scale", "max_gradient", "storage_sync_s",
                    "log_every", "placement_timeout_s", "episodes_per_texture", "huber_delta", "lr_final",
                    "lr_decay_episodes",
                    "eval_large_stimuli", "cpus_per_worker"]
        for name in positive:
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name} must be > 0, got {getattr(self, name)!r}")
        for name in ["seed", "episodes", "screen_speed_max", "eval_every", "eval_large_every", "critic_clip"]:
            if getattr(self, name) < 0:
                raise ConfigError(f"{name} must be >= 0, got {getattr(self, name)!r}")
        if self.max_staleness < -1:
            raise ConfigError(f"max_staleness must be >= 0, or -1 for 3*workers+8; got {self.max_staleness}")
        if self.screen_distance_max < self.screen_distance_min:
            raise ConfigError(
                f"screen_distance_max ({self.screen_distance_max}) must be >= "
                f"screen_distance_min ({self.screen_distance_min})")
        if not 0.0 <= self.epsilon <= 1.0:
            raise ConfigError(f"epsilon must be in [0, 1], got {self.epsilon}")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ConfigError(f"ema_decay must be in [0, 1), got {self.ema_decay}")
        if self.lr_final > 1.0:
            raise ConfigError(f"lr_final must be in (0, 1], got {self.lr_final}")
        if self.eval_large_stimuli < self.eval_stimuli:
            raise ConfigError(f"eval_large_stimuli ({self.eval_large_stimuli}) must be >= eval_stimuli "
                              f"({self.eval_stimuli})")
        if self.cpus_per_worker > 1 or worker_cpus(self.cpus_per_worker) <= 0:
            raise ConfigError(f"cpus_per_worker must be in [0.0001, 1] (Ray's resolution), got {self.cpus_per_worker}")
        if not self.screen_width_deg < 120:
            raise ConfigError(f"screen_width_deg must be < 120, got {self.screen_width_deg}")
        if self.pan_tilt_range_deg > 80 or self.vergence_max_deg > 80:
            raise ConfigError("pan_tilt_range_deg and vergence_max_deg must be <= 80")
        if self.texture_size < 64 or self.texture_size > 4096:
            raise ConfigError(f"texture_size must be in [64, 4096], got {self.texture_size}")
        if self.batch_size > self.buffer_size:
            raise ConfigError(
                f"batch_size ({self.batch_size}) must be <= buffer_size ({self.buffer_size})")
        if not 1 <= self.shards <= 7:
            raise ConfigError(f"shards must be in 1..7 (the network's parts: 4 autoencoders, 3 critics), got {self.shards}")
        if self.shards > 1 and self.mode != "gradients":
            raise ConfigError("shards > 1 is for --mode gradients (in learner mode one learner computes every update)")
        if self.learner_device != "auto" and self.mode != "learner":
            raise ConfigError(f"learner_device {self.learner_device!r} is for --mode learner (gradients mode computes "
                              "on the workers' CPUs)")
        if bool(self.grpc_tls_cert) != bool(self.grpc_tls_key):
            raise ConfigError("grpc_tls_cert and grpc_tls_key go together: give both, or neither")
        host, sep, port = self.grpc_address.rpartition(":")
        if not sep or not host or not port.isdigit() or not 0 <= int(port) < 65536:
            raise ConfigError(f"grpc_address must be host:port, got {self.grpc_address!r}")

    def replace(self, **changes: Any) -> Config:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def persistable(self) -> dict[str, Any]:
        """The fields as written to run.json, checkpoints and status replies: without the token,
        and the storage URIs with every query value but the known harmless ones redacted."""
        return {**self.to_dict(), "grpc_token": "", "storage": redacted_uri(self.storage),
                "resume": redacted_uri(self.resume)}

    @classmethod
    def from_dict(cls, values: dict[str, Any], *, source: str = "config") -> Config:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ConfigError(f"{source}: unknown field(s) {', '.join(unknown)}")
        return cls(**values)

    @classmethod
    def from_stored(cls, values: dict[str, Any], *, source: str = "config") -> tuple[Config, list[str]]:
        """A config as a checkpoint stored it, and the fields it lacked (written before they
        existed), filled with the values that reproduce its old behaviour (LEGACY_VALUES), not
        today's defaults."""
        known = {f.name for f in dataclasses.fields(cls)}
        missing = sorted(known - set(values))
        filled = {name: LEGACY_VALUES[name] for name in missing if name in LEGACY_VALUES}
        if "eval_large_stimuli" in missing:  # (before it, no test was larger than the periodic one)
            filled["eval_large_stimuli"] = max(100, int(values.get("eval_stimuli", 20)))
        return cls.from_dict({**values, **filled}, source=source), missing

    @classmethod
    def from_file(cls, path: str | Path) -> Config:
        """Read a .json or .toml file of field values (unnamed fields keep defaults)."""
        return cls.from_dict(read_file(path), source=str(path))


def read_file(path: str | Path) -> dict[str, Any]:
    """The field values of a .json or .toml config file (checked as names when a Config is made)."""
    path = Path(path)
    try:
        text = path.read_bytes()
    except OSError as e:
        raise ConfigError(f"cannot read config file {path}: {e.strerror}") from e
    try:
        if path.suffix == ".toml":
            values = tomllib.loads(text.decode())
        else:
            values = json.loads(text)
    except (ValueError, UnicodeDecodeError) as e:
        raise ConfigError(f"config file {path} is not valid {path.suffix or 'JSON'}: {e}") from e
    if not isinstance(values, dict):
        raise ConfigError(f"config file {path} must hold a table of field values")
    return values


def worker_cpus(cpus_per_worker: float) -> float:
    """The CPUs a worker asks Ray for: cpus_per_worker down to Ray's resolution of 0.0001, so
    k workers of 1/k fit k... cores (12 x 0.1666 = 1.9992 fits 2; 12 x 0.1667 would not)."""
    return math.floor(cpus_per_worker * 10_000 + 1e-9) / 10_000


def _check_types(cfg: Config) -> None:
    hints = typing.get_type_hints(Config)
    for f in dataclasses.fields(cfg):
        value, hint = getattr(cfg, f.name), hints[f.name]
        if typing.get_origin(hint) is Literal:
            if value not in typing.get_args(hint):
                choices = ", ".join(map(repr, typing.get_args(hint)))
                raise ConfigError(f"{f.name} must be one of {choices}, got {value!r}")
            continue
        ok = (isinstance(value, bool) if hint is bool
              else isinstance(value, int) and not isinstance(value, bool) if hint is int
              else isinstance(value, (int, float)) and not isinstance(value, bool) if hint is float
              else isinstance(value, hint))
        if not ok:
            raise ConfigError(f"{f.name} must be {hint.__name__}, got {value!r}")
        if hint is float and not math.isfinite(value):
            raise ConfigError(f"{f.name} must be finite, got {value!r}")

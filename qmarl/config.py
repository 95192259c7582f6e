"""The run configuration: one surface, three tables, loadable from TOML.

* ``[train]`` -- Algorithm 1 and the learning options (:class:`TrainConfig`'s fields);
* ``[env]`` -- passed unchanged to ``factory3d.make_env`` (scenario, drive, n_amrs,
  episode_rounds, reward weights w_d / w_b / w_W, quantity levels, precisions, ...); an absent
  key means the floor plan's default, and the CLI records the values actually used;
* ``[model.<scheme>]`` -- keyword arguments of that scheme's constructor (``qmarl.models.schemes``);
  a key the scheme does not take is an error naming the key.

A file may start with ``extends = "other.toml"`` (relative to itself): its tables are read
first and this file's keys override them, so ``configs/`` is a base file plus small
per-scheme files. The paper's literal Table II is ``configs/paper.toml``; every option that
is not in the paper is off there (its default here is the paper's value too).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

from qmarl.errors import ConfigError

__all__ = ["CONFIG_DIR", "TrainConfig", "default_config_path", "dump_toml", "load_config"]

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"
"""the project's configs: paper.toml (the paper, literally), default.toml, one per scheme"""

RENAMED = {
    "episodes": "'updates' (each update trains on one episode of each of the `envs` "
    "environments: training episodes = updates x envs)"
}
ENV_KEYS_IN_TRAIN = ("scenario", "drive", "n_amrs", "episode_rounds")
MODEL_KEYS_IN_TRAIN = ("beta_actor", "beta_critic", "n_rotations")
ADVANTAGES = ("td", "gae")
CREDITS = ("shared", "shares", "factors")
TEACHERS = ("none", "planner")


@dataclass
class TrainConfig:
    """Algorithm 1's settings; defaults are the paper's Table II and its Algorithm 1."""

    scheme: str = "proposed"
    """benchmark scheme: proposed, comp1, comp2, comp3, comp4 or rule"""
    updates: int = 1000
    """training updates (Algorithm 1's outer loop); each collects one episode from every one of
    the ``envs`` environments, so the run trains on ``updates x envs`` episodes (:attr:`episodes`)"""
    envs: int = 1
    """K environments stepped in lockstep per update (the paper: 1)"""
    workers: int = 0
    """worker processes stepping the environments (0: in this process)"""
    backend: str = "local"
    """where the ``workers`` run: local (processes of this machine) or ray (Ray actors anywhere
    in the cluster, the learner staying in this process; docs/distributed.md); the results are
    the same bits either way"""
    ray_address: str = ""
    """the Ray cluster of backend ray: "" starts a local Ray instance, "auto" joins the one
    ``ray start`` runs on this machine, "host:port" (or "ray://host:port") a cluster's head"""
    worker_timeout: float = 600.0
    """seconds an environment worker may take to answer one reset or step of its environments
    before it is taken for hung (0: wait forever). A hung Ray worker is killed and replaced like
    a dead one (its environments rebuilt from their seeds); a hung local worker stops the run
    with a one-line error and its last checkpoint"""
    seed: int = 0
    """seed of every random draw of the run"""
    device: str = "cpu"
    """torch device: cpu or cuda"""
    grad: str = "backprop"
    """gradients of the quantum circuits: backprop (autograd) or parameter_shift"""
    gamma: float = 0.99
    """discount factor (the paper gives none: our reading, docs/model.md)"""
    actor_lr: float = 1e-2
    """Adam learning rate of the actor"""
    critic_lr: float = 1e-3
    """Adam learning rate of the critic"""
    weight_decay: float = 1e-5
    """Adam weight decay"""
    target_update: int = 10
    """updates between copies of the critic into the target critic (advantage = td; the paper
    gives no period: our reading, docs/model.md)"""
    checkpoint_every: int = 1
    """updates between checkpoints (a checkpoint of these models is a few kB)"""
    normalize_advantage: bool = False
    """standardise the advantages over the batch in the actor loss (not in the paper)"""
    advantage: str = "td"
    """actor weight: td (the paper's one-step TD error on the target critic) or gae
    (generalised advantage estimation on the online critic, Schulman et al. 2016)"""
    gae_lambda: float = 0.95
    """lambda of GAE (advantage = gae); the critic regresses on the lambda-returns"""
    credit: str = "shared"
    """advantage per agent: shared (the paper: one TD error for all agents), shares (GAE on
    each agent's share of eq. 6 reported by the env, ``reward_share``, with the value split
    per agent: the VDN heads ``v(z^n)``, else ``V(s) / N``) or factors (as shares, but each
    action factor of each agent is credited with GAE on only the reward terms it moves,
    ``qmarl.models.codec.FACTOR_CREDIT``, against a critic that predicts every term; needs a factored
    actor, ``readout = "factored"``); shares and factors need advantage = gae"""
    epochs: int = 1
    """passes over each collected batch (the paper: 1)"""
    clip_ratio: float = 0.0
    """PPO's clipped importance ratio for epochs after the first (0: off, plain policy gradient)"""
    entropy_coef: float = 0.0
    """weight of the mean policy entropy bonus in the actor loss (0: off)"""
    reward_scale: float = 1.0
    """learning uses ``reward_scale * r`` so the returns fit the critic's output range (the
    quantum critic's V lies in [-beta_c, beta_c]); reported rewards are never scaled"""
    max_grad_norm: float = 0.0
    """clip each network's gradient norm to this value (0: off)"""
    lr_decay: bool = False
    """decay both learning rates linearly to 0 over the run"""
    teacher: str = "none"
    """behaviour cloning of a teacher's choices (:mod:`qmarl.learn.teacher`): none (the paper) or
    planner (the look-ahead ceiling, ``[model.planner]``, plays ``teacher_episodes`` episodes
    whose decisions the actor clones before the first update and, with ``teacher_weight``,
    beside the policy gradient)"""
    teacher_episodes: int = 0
    """episodes the teacher plays (their own reset seeds; rounds x N AMRs decisions each); 0:
    5 % of the run's training episodes, at least 1 (50 at the paper's budget of 1,000)"""
    teacher_steps: int = 300
    """Adam steps of cloning before the first update (learning rate ``actor_lr``)"""
    teacher_batch: int = 1024
    """demonstrations per cloning step (0: all of them)"""
    teacher_weight: float = 0.0
    """weight of the cloning loss added to the actor loss in every update (0: pre-training
    only), scaled like the actor loss by the rounds and agents of one episode"""
    teacher_temperature: float = 1.0
    """the cloning loss's temperature ``T``: the cross-entropy of ``softmax(logits / T)`` (eq.
    BC_T of :mod:`qmarl.learn.cloning`), whose optimum is the teacher's choice distribution
    given the observation raised to the power ``T``: above 1, the policy is sharper than what
    it clones (sampled play strays less from the teacher's mode); 1: the plain cross-entropy"""
    teacher_dagger: int = 0
    """DAgger (:mod:`qmarl.learn.dagger`): episodes the actor plays on its own, spread evenly
    over the updates, every state it visits labelled with the teacher's choice and added to the
    demonstrations (needs ``teacher_weight`` > 0); 0: none"""
    teacher_demos: str = ""
    """a demonstrations file several runs share (played and written when absent, refused when it
    was made for another env, planner or seed); empty: ``teacher.npz`` in the run directory"""
    teacher_workers: int = 0
    """processes that play the teacher's episodes when its demonstrations are not in the run
    directory or the cache (``qmarl.learn.teacher``; 0: one per core this process may use, 1: in
    this process); the demonstrations are the same bits either way"""
    env: dict = field(default_factory=dict)
    """``[env]``: keyword arguments of ``factory3d.make_env`` (absent: the floor plan's default)"""
    model: dict = field(default_factory=dict)
    """``[model.<scheme>]``: per-scheme constructor options, keyed by scheme name"""

    @classmethod
    def from_dict(cls, values: dict, where: str) -> TrainConfig:
        """A config from a checkpoint's or a task's dictionary, refusing unknown keys."""
        names = {f.name for f in fields(cls)}
        for old in set(values) & set(RENAMED):
            raise ConfigError(f"{where}: key '{old}' was renamed {RENAMED[old]}")
        unknown = sorted(set(values) - names)
        if unknown:
            raise ConfigError(
                f"{where}: unknown configuration key '{unknown[0]}' (written by another version?)"
            )
        return cls(**values).validate(where)

    # -- derived --------------------------------------------------------------------------
    @property
    def episodes(self) -> int:
        """Training episodes of the whole run: ``updates x envs``."""
        return self.updates * self.envs

    @property
    def demonstration_episodes(self) -> int:
        """The episodes the teacher plays: ``teacher_episodes``, or 5 % of :attr:`episodes`."""
        return self.teacher_episodes or max(1, round(0.05 * self.episodes))

    @property
    def scenario(self) -> str:
        """The floor plan of ``[env]`` (a built-in name or an MJCF path)."""
        return str(self.env.get("scenario", "lcd_factory"))

    def model_options(self) -> dict:
        """The chosen scheme's constructor options, defaults filled in."""
        from qmarl.models.schemes import get_scheme  # torch: a config loads without it (--help)

        return get_scheme(self.scheme).resolve(self.model.get(self.scheme, {}))

    def validate(self, where: str = "config") -> TrainConfig:
        from qmarl.models.schemes import SCHEMES  # (torch, as in model_options)

        def bad(key, msg):
            raise ConfigError(f"{where}: key '{key}': {msg}")

        types = {"int": int, "float": float, "str": str, "bool": bool, "dict": dict}
        for f in fields(self):
            v = getattr(self, f.name)
            want = types[f.type]
            if want is float and isinstance(v, int) and not isinstance(v, bool):
                setattr(self, f.name, float(v))
                v = float(v)
            if not isinstance(v, want) or (isinstance(v, bool) and want is not bool):
                bad(f.name, f"must be {'an' if want is int else 'a'} {f.type}, got {v!r}")
        if self.scheme not in SCHEMES:
            bad("scheme", f"unknown scheme {self.scheme!r}; choose one of {', '.join(SCHEMES)}")
        if self.grad not in ("backprop", "parameter_shift"):
            bad("grad", f"must be backprop or parameter_shift, got {self.grad!r}")
        if self.advantage not in ADVANTAGES:
            bad("advantage", f"must be one of {', '.join(ADVANTAGES)}, got {self.advantage!r}")
        if self.credit not in CREDITS:
            bad("credit", f"must be one of {', '.join(CREDITS)}, got {self.credit!r}")
        if self.credit in ("shares", "factors") and self.advantage != "gae":
            bad("credit", f"credit = {self.credit} needs advantage = gae")
        if self.teacher not in TEACHERS:
            bad("teacher", f"must be one of {', '.join(TEACHERS)}, got {self.teacher!r}")
        if self.teacher != "none" and not SCHEMES[self.scheme].learns:
            bad("teacher", f"scheme {self.scheme} does not learn: it has nothing to clone into")
        if self.teacher_dagger and (self.teacher == "none" or self.teacher_weight <= 0):
            bad(
                "teacher_dagger",
                "labels the actor's states for kickstarting: needs a teacher "
                "and teacher_weight > 0",
            )
        if not (math.isfinite(self.teacher_temperature) and self.teacher_temperature > 0.0):
            bad(
                "teacher_temperature",
                f"must be a finite number > 0, got {self.teacher_temperature}",
            )
        if self.backend not in ("local", "ray"):
            bad("backend", f"must be local or ray, got {self.backend!r}")
        if self.backend == "ray" and self.workers < 1:
            bad("workers", "backend = ray runs the environments in Ray workers: needs workers >= 1")
        if self.ray_address and self.backend != "ray":
            bad("ray_address", "is the cluster of backend = ray; set backend = ray too")
        if self.ray_address and not _ray_address_ok(self.ray_address):
            bad(
                "ray_address",
                f"must be auto, host:port or ray://host:port, got {self.ray_address!r}",
            )
        if self.device not in ("cpu", "cuda") and not self.device.startswith("cuda:"):
            bad("device", f"must be cpu or cuda, got {self.device!r}")
        for key, lo in (
            ("updates", 1),
            ("envs", 1),
            ("target_update", 1),
            ("checkpoint_every", 1),
            ("epochs", 1),
        ):
            if getattr(self, key) < lo:
                bad(key, f"must be >= {lo}, got {getattr(self, key)}")
        for key in (
            "workers",
            "seed",
            "teacher_episodes",
            "teacher_steps",
            "teacher_batch",
            "teacher_workers",
            "teacher_dagger",
        ):
            if getattr(self, key) < 0:
                bad(key, f"must be >= 0, got {getattr(self, key)}")
        for key in ("gamma", "gae_lambda"):
            if not (0.0 <= getattr(self, key) <= 1.0):
                bad(key, f"must be in [0, 1], got {getattr(self, key)}")
        for key in ("actor_lr", "critic_lr"):
            v = getattr(self, key)
            if not (math.isfinite(v) and 0.0 < v <= 1.0):
                bad(key, f"must be in (0, 1], got {v}")
        for key in (
            "weight_decay",
            "clip_ratio",
            "entropy_coef",
            "max_grad_norm",
            "worker_timeout",
            "teacher_weight",
        ):
            v = getattr(self, key)
            if not (math.isfinite(v) and v >= 0.0):
                bad(key, f"must be a finite number >= 0, got {v}")
        if not (math.isfinite(self.reward_scale) and self.reward_scale > 0.0):
            bad("reward_scale", f"must be a finite number > 0, got {self.reward_scale}")
        for key in MODEL_KEYS_IN_TRAIN:
            if key in self.env:
                bad(f"env.{key}", "is a model option; put it under [model.<scheme>]")
        for name, table in self.model.items():
            if name not in SCHEMES:
                bad(f"model.{name}", f"unknown scheme; choose one of {', '.join(SCHEMES)}")
            if not isinstance(table, dict):
                bad(f"model.{name}", "must be a table of the scheme's options")
            try:
                SCHEMES[name].resolve(table)
            except ConfigError as exc:
                raise ConfigError(f"{where}: {exc}") from None
        return self


def _ray_address_ok(address: str) -> bool:
    """``auto``, ``host:port`` or ``ray://host:port`` with a port in 1..65535."""
    if address == "auto":
        return True
    host, sep, port = address.removeprefix("ray://").rpartition(":")
    ok = bool(sep and host) and not any(c.isspace() or c in "/@" for c in host)
    return ok and port.isdigit() and 0 < int(port) < 65536


def default_config_path(scheme: str) -> Path:
    """The tuned config a run of ``scheme`` gets without ``--config``: ``configs/<scheme>.toml``
    (which extends ``configs/default.toml``), or ``configs/default.toml`` itself."""
    for path in (CONFIG_DIR / f"{scheme}.toml", CONFIG_DIR / "default.toml"):
        if path.is_file():
            return path
    raise ConfigError(f"{CONFIG_DIR}: the project's configs are missing (pass --config FILE)")


def _read_toml(path: Path, seen: tuple[Path, ...] = ()) -> dict:
    """A TOML file's tables with its ``extends`` chain merged in (the file's keys win)."""
    if not path.is_file():
        where = f" (extended by {seen[-1]})" if seen else ""
        raise ConfigError(f"{path}: config file not found{where}")
    if path.resolve() in seen:
        raise ConfigError(f"{path}: 'extends' forms a cycle")
    try:
        data = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: malformed TOML: {exc}") from None
    parent = data.pop("extends", None)
    if parent is None:
        return data
    if not isinstance(parent, str):
        raise ConfigError(f"{path}: key 'extends' must be a file name, got {parent!r}")
    base = _read_toml(path.parent / parent, (*seen, path.resolve()))
    for key, value in data.items():
        if isinstance(value, dict) and isinstance(base.get(key), dict):
            merged = dict(base[key])
            for k, v in value.items():  # one level deeper for [model.<scheme>]
                merged[k] = (merged[k] | v) if isinstance(v, dict) and k in merged else v
            base[key] = merged
        else:
            base[key] = value
    return base


def load_config(path: str | Path, base: TrainConfig | None = None) -> TrainConfig:
    """Read ``[train]``, ``[env]`` and ``[model.<scheme>]`` of a TOML file (see the module)."""
    path = Path(path)
    data = _read_toml(path)
    if "train" in data:
        train, others = data["train"], {k: v for k, v in data.items() if k != "train"}
    else:  # flat keys of [train]
        train = {k: v for k, v in data.items() if not isinstance(v, dict)}
        others = {k: v for k, v in data.items() if isinstance(v, dict)}
    for key in others:
        if key not in ("env", "model"):
            raise ConfigError(
                f"{path}: unknown table or key '{key}' (known tables: train, env, model)"
            )
    names = {f.name for f in fields(TrainConfig)} - {"env", "model"}
    for key in train:
        if key in RENAMED:
            raise ConfigError(f"{path}: key '{key}' was renamed {RENAMED[key]}")
        if key in ENV_KEYS_IN_TRAIN:
            raise ConfigError(f"{path}: key '{key}' belongs in the [env] table")
        if key in MODEL_KEYS_IN_TRAIN:
            raise ConfigError(f"{path}: key '{key}' belongs in a [model.<scheme>] table")
        if key not in names:
            raise ConfigError(f"{path}: unknown key '{key}' (known: {', '.join(sorted(names))})")
    cfg = base or TrainConfig()
    values = asdict(cfg) | train
    values["env"] = dict(cfg.env) | dict(data.get("env", {}))
    model = {k: dict(v) for k, v in cfg.model.items()}
    for name, table in dict(data.get("model", {})).items():
        if not isinstance(table, dict):
            raise ConfigError(f"{path}: key 'model.{name}' must be a [model.{name}] table")
        model[name] = model.get(name, {}) | table
    values["model"] = model
    return TrainConfig(**values).validate(str(path))


def _toml_value(v) -> str:
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(v)


def dump_toml(cfg: TrainConfig) -> str:
    """The config as TOML: every field, the env values and the chosen scheme's model options,
    so a run directory reproduces itself."""
    lines = ["# qmarl run configuration (every value used; see qmarl/config.py)", "[train]"]
    for f in fields(cfg):
        if f.name not in ("env", "model"):
            lines.append(f"{f.name} = {_toml_value(getattr(cfg, f.name))}")
    lines += ["", "[env]"]
    lines += [f"{k} = {_toml_value(v)}" for k, v in cfg.env.items() if v is not None]
    lines += ["", f"[model.{cfg.scheme}]"]
    lines += [f"{k} = {_toml_value(v)}" for k, v in cfg.model_options().items()]
    if cfg.teacher != "none" and cfg.teacher != cfg.scheme:  # the teacher's options too
        from qmarl.models.schemes import get_scheme

        lines += ["", f"[model.{cfg.teacher}]"]
        options = get_scheme(cfg.teacher).resolve(cfg.model.get(cfg.teacher, {}))
        lines += [f"{k} = {_toml_value(v)}" for k, v in options.items()]
    return "\n".join(lines) + "\n"


def _scheme_names() -> tuple[str, ...]:
    from qmarl.models.schemes import SCHEMES  # (torch, as in model_options)

    return tuple(SCHEMES)


def apply_overrides(cfg: TrainConfig, sets: list[str]) -> TrainConfig:
    """``table.key=value`` overrides (the value in TOML) onto ``cfg``: ``train.*``, ``env.*``,
    ``model.*`` (the run's scheme's options) and ``model.<scheme>.*`` (another scheme's, e.g.
    the teacher's ``model.planner.base``); the result validated."""
    for item in sets:
        key, _, raw = item.partition("=")
        try:
            value = tomllib.loads(f"v = {raw}")["v"]
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"--set {item!r}: the value is not TOML ({exc})") from None
        table, _, name = key.partition(".")
        if table == "train":
            setattr(cfg, name, value)
        elif table == "env":
            cfg.env = cfg.env | {name: value}
        elif table == "model":
            scheme, dot, option = name.partition(".")
            if not dot:  # model.<key>: the run's own scheme
                scheme, option = cfg.scheme, name
            elif scheme not in _scheme_names():
                raise ConfigError(
                    f"--set {item!r}: no scheme '{scheme}' (model.<scheme>.<key>; schemes: "
                    f"{', '.join(_scheme_names())})"
                )
            cfg.model = cfg.model | {scheme: cfg.model.get(scheme, {}) | {option: value}}
        else:
            raise ConfigError(f"--set {item!r}: the key must start with train., env. or model.")
    return cfg.validate("--set")

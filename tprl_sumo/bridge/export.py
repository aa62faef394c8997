"""A trained policy exported to ONNX or TorchScript, the observation scaling folded in (`tprl export`).

The env hands the policy a scale-free observation: each SI value divided by a length or speed of the ego and
its net (`envs.core.observation_scales`: r_s by the sensing range scaled to the ego's speed, r_d, d_l, d_r by
the lane width, v by the desired speed). The exported graph does that division itself, with the divisors of
the scenario the policy was trained on, so a client feeds the raw observation {r_s, r_d, d_l, d_r, v} in
metres and m/s, as `sim.observation` defines it.

Graph: input `obs` float32 [batch, n] (batch dynamic); outputs

- `probs` float32 [batch, 3]: the distribution `tprl evaluate --actions sample` draws from. PPO: softmax of the
  logits. DDQN: epsilon-greedy at the run's final `ddqn.eps_end` ((1 - eps) on the greedy action + eps / 3 on
  each), as `LoadedPolicy.sample` acts.
- `action` int64 [batch]: the greedy action (argmax of the scores; the first on a tie), what `--actions greedy`
  takes. 0 stay, 1 left, 2 right (`planning.commands.Command`).
- `scores` float32 [batch, 3]: the net's raw output (PPO logits, DDQN Q values).

Beside the model file, `FILE.json` says all that for a client (names, units, divisors, actions, outputs, what
was trained where, from which commit). See docs/bridge.md, "Policy export".
"""

from __future__ import annotations

import copy
import io
import json
import logging
import os
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from tprl_sumo import scenario as scenario_mod
from tprl_sumo.agents.policy import LoadedPolicy, load_policy, scenario_sha256
from tprl_sumo.atomic import atomic_write_bytes, atomic_write_text
from tprl_sumo.envs.core import EnvConfig, ego_sensing_range, observation_scales, observation_size
from tprl_sumo.errors import UserError
from tprl_sumo.layout import RunDir, read_json
from tprl_sumo.planning.commands import N_COMMANDS, Command
from tprl_sumo.scenario import Scenario
from tprl_sumo.sim.observation import OBS_NAMES
from tprl_sumo.sim.route import route_geometry

__all__ = ["FORMATS", "ONNX_OPSET", "INPUT_NAME", "OUTPUT_NAMES", "EXPORT_FORMAT", "ObservationScaling", "ExportResult",
           "ExportedPolicy", "training_scaling", "export_module", "export_policy", "sidecar_path"]

FORMATS = ("onnx", "torchscript")
#: the ONNX opset of the exported graph (torch 2.13's exporter default; onnxruntime >= 1.16 runs it)
ONNX_OPSET = 20
INPUT_NAME = "obs"
OUTPUT_NAMES = ("probs", "action", "scores")
#: the sidecar's `format` and `version`
EXPORT_FORMAT = "tprl-policy-export"
EXPORT_VERSION = 1
_UNITS = {"r_s": "m", "r_d": "m", "d_l": "m", "d_r": "m", "v": "m/s", "dv": "m/s"}
_DIVIDED_BY = {"r_s": "sensing_range", "r_d": "lane_width", "d_l": "lane_width", "d_r": "lane_width",
               "v": "desired_speed", "dv": "desired_speed"}


# ------------------------------------------------------------------------------------------- scaling
@dataclass(frozen=True)
class ObservationScaling:
    """What the env divided an ego's SI observation by in training: the divisors and what they came from."""

    names: tuple[str, ...]  # observation values, in order
    units: tuple[str, ...]
    divisors: tuple[float, ...]  # obs_scaled = obs_si / divisor
    divided_by: tuple[str, ...]  # sensing_range | lane_width | desired_speed, per value
    ego: str  # the ego of the training scenario they belong to
    sensing_range: float  # [m] scaled to the ego; also r_s when no vehicle is in range
    lane_width: float  # [m] mean lane width of the ego's route
    desired_speed: float  # [m/s]
    randomized_speed_factor: tuple[float, float] | None  # trained with env.randomize over this speed factor


def _observation_names(observation: str, k_nearest: int) -> tuple[str, ...]:
    names = list(OBS_NAMES)
    if observation == "extended":
        for k in range(1, k_nearest + 1):
            names += [f"near{k}_r_s", f"near{k}_r_d", f"near{k}_dv"]
    return tuple(names)


def _base(name: str) -> str:
    return name.split("_", 1)[1] if name.startswith("near") else name


def _training_scenario(policy: LoadedPolicy, scenario: str | Path | None) -> tuple[Scenario, Path]:
    """The scenario file the policy was trained on: `scenario` if given, else the run's env.scenario, else the
    built-in scenario of the recorded name; its name must be the recorded one."""
    recorded = policy.config.get("env", {}).get("scenario")
    if scenario is not None:
        candidates = [("--scenario", scenario)]
    else:
        candidates = [("the run's env.scenario", recorded)] if recorded else []
        candidates.append(("the recorded scenario name", policy.scenario))
    tried = []
    for what, cand in candidates:
        path = scenario_mod.resolve_path(str(cand))
        if path.is_file():
            break
        tried.append(f"{what} {cand!r}")
    else:
        raise UserError(f"{policy.path}: cannot find the scenario it was trained on (tried {'; '.join(tried)}); "
                        f"pass the scenario file with --scenario")
    what = "--scenario" if scenario is not None else "env.scenario"
    sc = scenario_mod.load(path)
    if sc.name != policy.scenario:
        raise UserError(f"{what}: {path} is scenario {sc.name!r}, but {policy.path} was trained on "
                        f"{policy.scenario!r}; the folded scaling must be the training scenario's")
    recorded_sha = policy.meta.get("scenario_sha256")
    if recorded_sha is not None and scenario_sha256(str(path)) != recorded_sha:
        raise UserError(f"{what}: {path} is not the file {policy.path} was trained on (its SHA-256 differs from "
                        f"the one recorded at training: edited since?), so its observation scaling may not be the "
                        f"one the policy saw; pass the training-time file with --scenario")
    return sc, path


def training_scaling(policy: LoadedPolicy, sc: Scenario, ego: str | None = None) -> ObservationScaling:
    """The divisors the env used for `policy`'s observations on its training scenario `sc` (`ego`: which ego's,
    needed only when the egos' vehicles or routes differ)."""
    env_cfg = policy.config.get("env", {})
    observation = str(env_cfg.get("observation", "paper"))
    defaults = EnvConfig()
    k_nearest = int(env_cfg.get("k_nearest", defaults.k_nearest))
    cfg = EnvConfig(observation=observation, k_nearest=k_nearest,
                    sensing_range=float(env_cfg.get("sensing_range", defaults.sensing_range)))
    if observation_size(cfg) != policy.obs_size:
        raise UserError(f"{policy.path}: the policy takes {policy.obs_size} observation values, but its "
                        f"{observation!r} observation has {observation_size(cfg)} in this version")
    egos = {v.id: v for v in sc.egos}
    if not egos:
        raise UserError(f"{sc.path or sc.name}: scenario {sc.name!r} has no ego, so no observation scaling to fold")
    if ego is not None and ego not in egos:
        raise UserError(f"--ego: scenario {sc.name!r} has no ego {ego!r}; its egos: {', '.join(egos)}")
    widths = {vid: route_geometry(str(sc.net_file), v.route, v.loop).lane_width for vid, v in egos.items()}
    per_ego = {vid: observation_scales(cfg, v, widths[vid]) for vid, v in egos.items()}
    if ego is None:
        ego = next(iter(egos))
        differ = [vid for vid, s in per_ego.items() if not np.array_equal(s, per_ego[ego])]
        if differ:
            table = "; ".join(f"{vid}: {np.round(s, 6).tolist()}" for vid, s in per_ego.items())
            raise UserError(f"--ego: the egos of {sc.name!r} were scaled differently in training ({table}); "
                            f"name the one the export is for")
    spec = egos[ego]
    names = _observation_names(observation, k_nearest)
    randomized = env_cfg.get("randomize", False) and sc.randomize.speed_factor is not None
    return ObservationScaling(
        names=names, units=tuple(_UNITS[_base(n)] for n in names),
        divisors=tuple(float(x) for x in per_ego[ego]), divided_by=tuple(_DIVIDED_BY[_base(n)] for n in names),
        ego=ego, sensing_range=float(ego_sensing_range(cfg, spec, widths[ego])), lane_width=float(widths[ego]),
        desired_speed=float(spec.desired_speed),
        randomized_speed_factor=tuple(sc.randomize.speed_factor) if randomized else None,  # type: ignore[arg-type]
    )


# ------------------------------------------------------------------------------------------- the graph
class ExportedPolicy(nn.Module):
    """Raw SI observation [batch, n] -> (probs [batch, 3], action [batch], scores [batch, 3]); see the module
    docstring. `epsilon` None: PPO (probs = softmax); a number: DDQN (probs = epsilon-greedy)."""

    def __init__(self, net: nn.Module, divisors: tuple[float, ...], epsilon: float | None) -> None:
        super().__init__()
        layers = list(net.children()) if isinstance(net, nn.Sequential) else [net]
        self.net = nn.Sequential(*copy.deepcopy(layers)).eval()  # a plain Sequential: TorchScript-able
        for p in self.net.parameters():
            p.requires_grad_(False)
        self.register_buffer("divisors", torch.tensor(divisors, dtype=torch.float32))
        self.greedy_mix = epsilon is not None
        self.epsilon = 0.0 if epsilon is None else float(epsilon)
        self.n_actions = N_COMMANDS

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        # (a buffer: mypy sees Tensor | Module; a class annotation would stop TorchScript)
        scores = self.net(obs / self.divisors)  # type: ignore[operator]
        action = torch.argmax(scores, dim=-1)
        if self.greedy_mix:
            onehot = (torch.arange(self.n_actions, device=obs.device) == action.unsqueeze(-1)).to(scores.dtype)
            probs = onehot * (1.0 - self.epsilon) + self.epsilon / self.n_actions
        else:
            probs = torch.softmax(scores, dim=-1)
        return probs, action, scores


def export_module(policy: LoadedPolicy, scaling: ObservationScaling) -> ExportedPolicy:
    """The eager module that gets exported: `policy`'s net behind the folded `scaling`."""
    epsilon = None
    if policy.algo == "ddqn":
        epsilon = float(policy.config.get("ddqn", {}).get("eps_end", 0.05))
    elif policy.algo != "ppo":
        raise UserError(f"{policy.path}: algo {policy.algo!r} cannot be exported (ppo or ddqn)")
    return ExportedPolicy(policy.net, scaling.divisors, epsilon).eval()


@contextmanager
def _quiet_exporter() -> Iterator[None]:
    """The ONNX exporter's notes (torchvision ops skipped, deprecations) are not the user's business."""
    log = logging.getLogger("torch.onnx")
    level = log.level
    log.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            yield
    finally:
        log.setLevel(level)


def _example(n: int) -> torch.Tensor:
    return torch.zeros(4, n, dtype=torch.float32)


def _onnx_bytes(module: ExportedPolicy, n: int, opset: int) -> bytes:
    import importlib.util

    missing = [m for m in ("onnx", "onnxscript") if importlib.util.find_spec(m) is None]
    if missing:
        raise UserError(f"--format onnx needs {' and '.join(missing)}: pip install 'tprl-sumo[export]' "
                        f"(or pip install onnx onnxscript)")
    import onnx

    with _quiet_exporter(), torch.no_grad():
        program = torch.onnx.export(module, (_example(n),), dynamo=True, opset_version=opset,
                                    input_names=[INPUT_NAME], output_names=list(OUTPUT_NAMES),
                                    dynamic_shapes=({0: torch.export.Dim("batch")},), verbose=False,
                                    optimize=True, report=False)
    if program is None:  # (only without a file argument it returns the program; this cannot happen)
        raise RuntimeError("torch.onnx.export returned no ONNX program")
    model = program.model_proto
    onnx.checker.check_model(model, full_check=True)
    return model.SerializeToString()


def _torchscript_bytes(module: ExportedPolicy) -> bytes:
    buf = io.BytesIO()
    with _quiet_exporter():  # (torch 2.13 marks TorchScript deprecated in favour of torch.export)
        torch.jit.save(torch.jit.script(module), buf)
    return buf.getvalue()


def _probe_observations(scaling: ObservationScaling, n: int = 64) -> np.ndarray:
    """Observations over the ranges an ego sees (the self-check's input)."""
    rng = np.random.default_rng(0)
    return (rng.uniform(-1.2, 1.2, size=(n, len(scaling.divisors))) * np.asarray(scaling.divisors)).astype(np.float32)


def _self_check(data: bytes, fmt: str, module: ExportedPolicy, scaling: ObservationScaling) -> None:
    """Run the written bytes once (TorchScript: torch.jit.load; ONNX: onnx's reference evaluator) against the
    eager module: an exporter that changed the arithmetic is a bug, reported before anything is written."""
    obs = _probe_observations(scaling)
    with torch.no_grad():
        want = [t.numpy() for t in module(torch.from_numpy(obs))]
    if fmt == "torchscript":
        with _quiet_exporter():
            loaded = torch.jit.load(io.BytesIO(data))
        with torch.no_grad():
            got: list[Any] = [t.numpy() for t in loaded(torch.from_numpy(obs))]
    else:
        import onnx
        from onnx.reference import ReferenceEvaluator

        got = list(ReferenceEvaluator(onnx.load_from_string(data)).run(None, {INPUT_NAME: obs}))
    for name, w, g in zip(OUTPUT_NAMES, want, got):
        if name == "action":
            ok = np.array_equal(np.asarray(g), w)
        else:
            ok = np.asarray(g).shape == w.shape and np.allclose(g, w, rtol=1e-5, atol=1e-5)
        if not ok:
            raise RuntimeError(f"the {fmt} export's {name!r} differs from the policy's on probe observations "
                               f"(an exporter bug; please report it)")


# ------------------------------------------------------------------------------------------- the sidecar
def sidecar_path(out: Path) -> Path:
    """The JSON that describes an exported model file: FILE + '.json'."""
    return out.with_name(out.name + ".json")


def _run_summary(policy: LoadedPolicy) -> dict[str, Any]:
    """summary.json of the run the policy file belongs to (policy.pt or checkpoints/*.pt), if any."""
    for root in (policy.path.parent, policy.path.parent.parent):
        run = RunDir(root)
        if run.summary.is_file() and run.config.is_file():
            try:
                data = read_json(run.summary)
            except (OSError, ValueError):
                return {}
            return data if isinstance(data, dict) else {}
    return {}


def _sidecar(policy: LoadedPolicy, sc: Scenario, scenario_file: Path, scaling: ObservationScaling, fmt: str,
             opset: int, out: Path) -> dict[str, Any]:
    from tprl_sumo import __version__

    build = policy.meta.get("build") or {}
    summary = _run_summary(policy)
    n = len(scaling.names)
    algo = policy.algo
    eps = float(policy.config.get("ddqn", {}).get("eps_end", 0.05)) if algo == "ddqn" else None
    probs_meaning = ("softmax of the logits: the distribution PPO samples from (tprl evaluate --actions sample)"
                     if algo == "ppo" else
                     f"epsilon-greedy at the run's ddqn.eps_end = {eps}: 1 - eps + eps/3 on the greedy action, "
                     f"eps/3 on the others (tprl evaluate --actions sample); a DDQN has no other distribution")
    run_cfg = policy.config.get("run", {})
    return {
        "format": EXPORT_FORMAT,
        "version": EXPORT_VERSION,
        "model_file": out.name,
        "model_format": fmt,
        "onnx_opset": opset if fmt == "onnx" else None,
        "exported_by": {"tprl_sumo": __version__, "torch": torch.__version__},
        "policy": {
            "file": str(policy.path),
            "algo": algo,
            "variant": policy.variant,
            "epoch": policy.epoch,
            "rules": list(policy.rule_names),
            "ddqn_eps_end": eps,
        },
        "trained": {
            "scenario": sc.name,
            "scenario_file": str(scenario_file),
            # the file's SHA-256, and whether it equals the one recorded at training (null: the run predates it)
            "scenario_sha256": (sha := scenario_sha256(str(scenario_file))),
            "scenario_verified": sha == policy.meta["scenario_sha256"] if policy.meta.get("scenario_sha256") else None,
            "seed": run_cfg.get("seed"),
            "tprl_sumo": build.get("tprl_sumo", summary.get("version")),
            "commit": build.get("commit"),
            "commit_dirty": build.get("dirty"),
            # the decision period: how often the trained agent picked an action (tprl variants hold it)
            "step_length_s": sc.step_length,
            "decision_period_steps": sc.decision_period,
        },
        "input": {
            "name": INPUT_NAME,
            "dtype": "float32",
            "shape": ["batch", n],
            "observation": policy.config.get("env", {}).get("observation", "paper"),
            "names": list(scaling.names),
            "units": list(scaling.units),
            "meaning": "the raw observation of tprl_sumo.sim.observation in SI units: r_s along the ego's route "
                       "to the nearest vehicle's centre (+ ahead; +sensing_range_m with none in range), r_d its "
                       "lateral offset (+ left), d_l / d_r from the ego's centre to its lane's left / right "
                       "boundary, v the ego's speed",
        },
        "scaling": {
            "folded": True,
            "graph": "obs / divisors (float32), then the policy net",
            "divisors": list(scaling.divisors),
            "divided_by": list(scaling.divided_by),
            "ego": scaling.ego,
            "sensing_range_m": scaling.sensing_range,
            "lane_width_m": scaling.lane_width,
            "desired_speed_m_s": scaling.desired_speed,
            "randomized_speed_factor": (list(scaling.randomized_speed_factor)
                                        if scaling.randomized_speed_factor is not None else None),
        },
        "actions": {str(int(c)): c.name.lower() for c in Command},
        "outputs": [
            {"name": "probs", "dtype": "float32", "shape": ["batch", N_COMMANDS], "meaning": probs_meaning},
            {"name": "action", "dtype": "int64", "shape": ["batch"],
             "meaning": "the greedy action: argmax of scores (first on a tie), as tprl evaluate --actions greedy"},
            {"name": "scores", "dtype": "float32", "shape": ["batch", N_COMMANDS],
             "meaning": "the net's output: PPO logits" if algo == "ppo" else "the net's output: DDQN Q values"},
        ],
    }


# ------------------------------------------------------------------------------------------- export
@dataclass(frozen=True)
class ExportResult:
    """What `export_policy` wrote."""

    model: Path
    sidecar: Path
    meta: dict[str, Any]


def _check_out(out: Path, source: Path, force: bool) -> None:
    if out.is_dir():
        raise UserError(f"--out: {out} is a directory; give the model file to write (e.g. {out}/policy.onnx)")
    side = sidecar_path(out)
    for p in (out, side):
        if p.resolve() == source.resolve():
            raise UserError(f"--out: {p} is the policy file being exported")
        if p.exists() and not force:
            raise UserError(f"--out: {p} exists; pass --force to replace it")
        if p.is_dir():
            raise UserError(f"--out: {p} is a directory")
    parent = out.parent if str(out.parent) else Path(".")
    existing = parent
    while not existing.exists() and existing != existing.parent:  # (created only when the export is written)
        existing = existing.parent
    if not existing.is_dir():
        raise UserError(f"--out: cannot create the directory {parent}: {existing} is not a directory")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise UserError(f"--out: the directory {existing} is not writable")


def _make_parent(out: Path) -> None:
    """Create `--out`'s directory, once the export has passed its checks (a failed export leaves nothing)."""
    parent = out.parent if str(out.parent) else Path(".")
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"--out: cannot create the directory {parent} ({exc.strerror or exc})") from None


def export_policy(source: str | Path, fmt: str, out: str | Path, *, ego: str | None = None,
                  scenario: str | Path | None = None, opset: int = ONNX_OPSET, force: bool = False) -> ExportResult:
    """Export the policy of a run directory or checkpoint (`source`, as `load_policy` takes it) to `out` in
    `fmt` (onnx | torchscript), with the training scenario's observation scaling folded in, and its sidecar
    `out + '.json'`. Both are written atomically, after the export was checked, so a failure leaves neither.

    `ego`: whose scaling when the training scenario's egos differ; `scenario`: the training scenario file, when
    the one the run recorded has moved; `force`: replace existing files.
    """
    if fmt not in FORMATS:
        raise UserError(f"--format: must be one of {', '.join(FORMATS)} (got {fmt!r})")
    if fmt == "onnx" and not 18 <= int(opset) <= ONNX_OPSET:
        raise UserError(f"--opset: the exporter writes opsets 18..{ONNX_OPSET} (got {opset!r})")
    src = Path(source)
    if not src.exists():
        raise UserError(f"RUN_DIR_OR_CHECKPOINT: {src} does not exist (a `tprl train` run directory, its "
                        f"policy.pt, or a checkpoint file)")
    out = Path(out)
    policy = load_policy(src)
    _check_out(out, policy.path, force)
    sc, scenario_file = _training_scenario(policy, scenario)
    scaling = training_scaling(policy, sc, ego)
    module = export_module(policy, scaling)
    n = len(scaling.divisors)
    data = _onnx_bytes(module, n, int(opset)) if fmt == "onnx" else _torchscript_bytes(module)
    _self_check(data, fmt, module, scaling)
    meta = _sidecar(policy, sc, scenario_file, scaling, fmt, int(opset), out)
    side = sidecar_path(out)
    old = out.read_bytes() if out.is_file() else None  # (--force) put back if the sidecar cannot be written
    _make_parent(out)
    try:
        atomic_write_bytes(out, data)
        try:
            atomic_write_text(side, json.dumps(meta, indent=1) + "\n")
        except OSError:
            if old is None:
                out.unlink(missing_ok=True)
            else:
                atomic_write_bytes(out, old)
            raise
    except OSError as exc:
        raise UserError(f"--out: cannot write {out} or {side.name} ({exc.strerror or exc})") from None
    return ExportResult(model=out, sidecar=side, meta=meta)

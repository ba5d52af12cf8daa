"""The pickle-free file format of a trained policy: reading, checking and writing it.

A policy is a directory holding

* ``policy.json``: the description of the network: format and version, algorithm,
  ``obs_size`` and ``action_size``, hidden and output activation, dtype, the
  layers (name, inputs, outputs) in order, the forward pass in words, and the
  sha256 of ``policy.npz`` and ``normalization.npz`` (the three files of one save);
* ``policy.npz``: the weights of the deterministic actor, ``<name>.weight``
  (out, in) and ``<name>.bias`` (out,) per layer, float32 as trained;
* ``normalization.npz``: the ``VecNormalize`` observation statistics (mean, var,
  count, clip_obs, epsilon) and a JSON ``metadata`` block: algorithm, env id, env
  and wrapper settings, N, power bounds, the YAML entry, the git revision, seeds,
  environment steps and wall time of training;
* ``hyperparams.yml``: the YAML entry it was trained with;
* ``model.zip`` (training runs only, not the shipped policy): SB3's full model, for
  resuming training. It is a pickle; :class:`agents.rl.RLAgent` never opens it unless
  asked with ``trusted=True`` (trusted files only).

Nothing in the first four is pickled: every ``.npz`` is read with
``allow_pickle=False``, and each file is checked on load against the expected
layout (``ValueError`` naming the file and the entry). A directory is written
as one (:func:`lpbf_env.io.atomic_dir`): a writer that dies leaves the previous
policy whole.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import io
import json
import os
import re
import zipfile
import zlib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from lpbf_env.io import atomic_dir

DEFAULT_POLICY_DIR = Path(__file__).resolve().parent.parent / "data" / "rl"
"""The shipped policy (SAC on the brick)."""

ALGOS = ("sac", "ppo")

NETWORK_FILE = "policy.json"
"""Description of the network (JSON)."""
WEIGHTS_FILE = "policy.npz"
"""Weights of the network (npz, no pickles)."""
NORM_FILE = "normalization.npz"
"""Observation statistics and metadata (npz, no pickles)."""
YAML_FILE = "hyperparams.yml"
MODEL_FILE = "model.zip"
"""SB3's full model (a pickle; read only with ``trusted=True`` and to resume training)."""

POLICY_FORMAT = "lpbf-gym-mlp-policy"
POLICY_VERSION = 1
NORM_ENTRIES = ("mean", "var", "count", "clip_obs", "epsilon", "metadata")
MAX_FILE_BYTES = 64 * 2**20
"""Largest ``.npz`` a policy loader reads, bytes (the shipped one holds ~20 kB)."""
MAX_JSON_BYTES = 2**20
MAX_WIDTH = 4096
"""Widest layer ``policy.json`` may declare."""
_DESC_KEYS = ("format", "version", "algo", "obs_size", "action_size", "activation",
              "output_activation", "dtype", "layers", "sha256", "forward", "source")
_OUTPUT_ACT = {"sac": "tanh", "ppo": "identity"}  # SAC squashes; PPO's mean is clipped
_NAME = re.compile(r"[A-Za-z0-9_.]{1,64}")


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _npz_bytes(**arrays: Any) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def _read_bytes(path: Path, what: str, max_bytes: int) -> bytes:
    """The bytes of ``path`` (at most ``max_bytes``); the hash and the parse see the same."""
    if not path.is_file():
        raise FileNotFoundError(f"{what} file {path} not found")
    with open(path, "rb") as fh:
        data = fh.read(max_bytes + 1)
    if len(data) > max_bytes:
        raise ValueError(f"{path}: {what} file is larger than {max_bytes} bytes")
    return data


def _read_npz(path: Path, what: str, entries: Sequence[str]) -> tuple[dict[str, np.ndarray], str]:
    """Exactly ``entries`` of an ``.npz`` (``allow_pickle=False``) and the file's sha256.

    A missing or extra entry, an entry that needs unpickling, an oversized or a
    truncated / corrupt file raise ``ValueError`` naming the file (and the entry).
    """
    data = _read_bytes(path, what, MAX_FILE_BYTES)
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as zf:
            size = sum(info.file_size for info in zf.infolist())
        if size > MAX_FILE_BYTES:
            raise ValueError(f"entries hold {size} bytes uncompressed (limit {MAX_FILE_BYTES})")
        z = np.load(io.BytesIO(data), allow_pickle=False)
        if not hasattr(z, "files"):
            raise ValueError("a bare .npy array, not an .npz archive")
    except (OSError, EOFError, ValueError, zipfile.BadZipFile, zlib.error) as exc:
        raise ValueError(f"{path} is not a valid {what} file ({type(exc).__name__}: "
                         f"{exc})") from exc
    with z:
        found = set(z.files)
        missing = [e for e in entries if e not in found]
        extra = sorted(found - set(entries))
        if missing:
            raise ValueError(f"{path}: {what} file has no entry {missing[0]!r} "
                             f"(expected {list(entries)})")
        if extra:
            raise ValueError(f"{path}: {what} file has unexpected entry {extra[0]!r} "
                             f"(expected {list(entries)})")
        out = {}
        for name in entries:
            try:
                out[name] = z[name]
            except (OSError, EOFError, ValueError, zipfile.BadZipFile, zlib.error) as exc:
                raise ValueError(f"{path}: entry {name!r} of the {what} file is not a readable "
                                 f"array ({type(exc).__name__}: {exc})") from exc
    return out, _sha256(data)


def _finite_scalar(path: Path, name: str, value: np.ndarray, positive: bool) -> float:
    a = np.asarray(value)
    if a.shape != () or a.dtype.kind not in "fiu":
        raise ValueError(f"{path}: field {name!r} must be a real scalar, got dtype {a.dtype} "
                         f"shape {a.shape}")
    x = float(a)
    if not np.isfinite(x) or (positive and x <= 0.0):
        raise ValueError(f"{path}: field {name!r} = {x} must be finite"
                         + (" and > 0" if positive else ""))
    return x


def _check_vector(path: Path, name: str, value: np.ndarray, n: int,
                  nonnegative: bool = False) -> np.ndarray:
    a = np.asarray(value)
    if a.shape != (n,) or a.dtype.kind not in "fiu":
        raise ValueError(f"{path}: field {name!r} has dtype {a.dtype} shape {a.shape}; "
                         f"expected a real vector of shape ({n},) (the policy input)")
    a = a.astype(np.float64)
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{path}: field {name!r} holds non-finite values {a.tolist()}")
    if nonnegative and np.any(a < 0.0):
        raise ValueError(f"{path}: field {name!r} holds negative values {a.tolist()}")
    return a


def load_normalization(path: str | os.PathLike, n_obs: int | None = None) -> dict[str, Any]:
    """Validated statistics and metadata of a ``normalization.npz``.

    :param n_obs: size of the policy input the statistics must match (None: the size
        the metadata gives, whose fields are checked too).
    :return: ``mean``, ``var`` (float64 (n_obs,)), ``count``, ``clip_obs``, ``epsilon``
        (float), ``metadata`` (dict) and ``sha256`` of the file.
    :raises ValueError: naming the file and the field: a missing or extra entry, a
        non-finite mean, a non-finite or negative variance, ``count``, ``clip_obs`` or
        ``epsilon`` not finite and > 0, shapes that differ from ``n_obs``, metadata that
        is not a JSON object.
    """
    path = Path(path)
    z, digest = _read_npz(path, "normalisation statistics", NORM_ENTRIES)
    raw = z["metadata"]
    if raw.shape != () or raw.dtype.kind != "U":
        raise ValueError(f"{path}: field 'metadata' must be a JSON string")
    try:
        meta = json.loads(str(raw))
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: field 'metadata' is not valid JSON ({exc})") from exc
    if not isinstance(meta, dict):
        raise ValueError(f"{path}: field 'metadata' must be a JSON object")
    if n_obs is None:
        _check_metadata(path, meta)
        n_obs = _obs_size(meta)
    stats: dict[str, Any] = {"mean": _check_vector(path, "mean", z["mean"], n_obs)}
    stats["var"] = _check_vector(path, "var", z["var"], n_obs, nonnegative=True)
    for name in ("count", "clip_obs", "epsilon"):
        stats[name] = _finite_scalar(path, name, z[name], positive=True)
    stats["metadata"] = meta
    stats["sha256"] = digest
    return stats


def _check_metadata(path: Path, meta: Mapping[str, Any]) -> None:
    """The metadata fields :class:`RLAgent` relies on, with their types and ranges."""
    def num(key: str, integer: bool, lo: float) -> float:
        if key not in meta:
            raise ValueError(f"{path}: metadata has no field {key!r}")
        v = meta[key]
        ok = isinstance(v, int | float) and not isinstance(v, bool) and np.isfinite(v)
        if not ok or (integer and float(v) != int(v)) or v < lo:
            raise ValueError(f"{path}: metadata field {key!r} = {v!r} must be a finite "
                             f"{'integer' if integer else 'number'} >= {lo}")
        return float(v)

    if meta.get("algo") not in ALGOS:
        raise ValueError(f"{path}: metadata field 'algo' = {meta.get('algo')!r}; "
                         f"expected one of {ALGOS}")
    n = num("n_controls", True, 1)
    if not 1 <= num("n_knots", True, 1) <= n:
        raise ValueError(f"{path}: metadata field 'n_knots' = {meta['n_knots']} must be in "
                         f"[1, n_controls={int(n)}]")
    num("n_layers", True, 1)
    if num("power_min", False, 0.0) >= num("power_max", False, 0.0):
        raise ValueError(f"{path}: metadata fields 'power_min' = {meta['power_min']} and "
                         f"'power_max' = {meta['power_max']} must satisfy power_min < power_max")
    for key in ("mask_in_obs", "layer_in_obs"):
        if key in meta and not isinstance(meta[key], bool):
            raise ValueError(f"{path}: metadata field {key!r} = {meta[key]!r} must be a bool")
    if meta.get("features", "layer") not in ("layer", "control"):
        raise ValueError(f"{path}: metadata field 'features' = {meta.get('features')!r}; "
                         "expected 'layer' or 'control'")
    for key in ("residual_span_W", "target_depth"):  # a span or a target of 0 is no policy
        if meta.get(key) is not None and num(key, False, 0.0) <= 0.0:
            raise ValueError(f"{path}: metadata field {key!r} = {meta[key]!r} must be above 0")


def _obs_size(meta: Mapping[str, Any]) -> int:
    """Size of the policy input: theta, the layer index, the mask (as the metadata says),
    or the control features (``features="control"``,
    :data:`agents.rl.wrappers.CONTROL_FEATURES`)."""
    if meta.get("features", "layer") == "control":
        from agents.rl.wrappers import CONTROL_FEATURES

        return len(CONTROL_FEATURES)
    return (1 + int(bool(meta.get("layer_in_obs", True)))
            + (int(meta["n_controls"]) if meta.get("mask_in_obs", False) else 0))


def _sb3_layers(model) -> tuple[str, list[tuple[str, np.ndarray, np.ndarray]], str]:
    """The deterministic actor of an SB3 SAC or PPO MLP policy: hidden activation,
    ``[(name, weight (out, in), bias (out,)), ...]`` (float32 as trained) and the output
    activation.

    SAC: ``actor.latent_pi`` then ``actor.mu`` then tanh (the squashing);
    PPO: ``mlp_extractor.policy_net`` then ``action_net`` (the mean, clipped by the caller).
    Every hidden linear layer must be followed by the same activation (SB3's MLPs are).
    """
    import torch.nn as nn

    pol = model.policy
    if hasattr(pol, "actor"):  # SAC
        if getattr(pol.actor, "use_sde", False):
            raise ValueError("gSDE policies are not supported by RLAgent")
        hidden, head, names, out_act = list(pol.actor.latent_pi), pol.actor.mu, "latent_pi", "tanh"
    else:  # PPO (ActorCriticPolicy)
        hidden, head = list(pol.mlp_extractor.policy_net), pol.action_net
        names, out_act = "mlp_extractor.policy_net", "identity"
    kinds = {nn.ReLU: "relu", nn.Tanh: "tanh"}
    linears: list[tuple[str, np.ndarray, np.ndarray]] = []
    acts = set()
    for i, m in enumerate(hidden):
        if isinstance(m, nn.Linear) and i % 2 == 0:
            linears.append((f"{names}.{i}", m.weight.detach().numpy().copy(),
                            m.bias.detach().numpy().copy()))
        elif type(m) in kinds and i % 2 == 1:
            acts.add(kinds[type(m)])
        else:
            raise ValueError(f"policy layer {i} ({type(m).__name__}) is not supported by "
                             "RLAgent: expected Linear and ReLU/Tanh in turn")
    if len(hidden) % 2 or len(acts) > 1 or not isinstance(head, nn.Linear):
        raise ValueError("policy network is not an MLP of Linear layers with one activation")
    head_name = "mu" if out_act == "tanh" else "action_net"
    linears.append((head_name, head.weight.detach().numpy().copy(),
                    head.bias.detach().numpy().copy()))
    return (acts.pop() if acts else "relu"), linears, out_act


def _network_description(algo: str, activation: str,
                         linears: Sequence[tuple[str, np.ndarray, np.ndarray]],
                         out_act: str) -> dict[str, Any]:
    import stable_baselines3

    return {
        "format": POLICY_FORMAT, "version": POLICY_VERSION, "algo": algo,
        "obs_size": int(linears[0][1].shape[1]), "action_size": int(linears[-1][1].shape[0]),
        "activation": activation, "output_activation": out_act,
        "dtype": str(linears[0][1].dtype),
        "layers": [{"name": n, "in": int(w.shape[1]), "out": int(w.shape[0])}
                   for n, w, _ in linears],
        "forward": ("z = normalised input; for each hidden layer z = activation(W z + b); "
                    "last layer z = output_activation(W z + b); action = clip(z, -1, 1) "
                    f"in [-1, 1]^action_size; W = {WEIGHTS_FILE}['<name>.weight'] "
                    "(out, in), b = ['<name>.bias'] (out,)"),
        "source": f"stable-baselines3 {stable_baselines3.__version__} {algo.upper()} "
                  "deterministic actor"}


def _write_policy_files(d: Path, algo: str, activation: str,
                        linears: Sequence[tuple[str, np.ndarray, np.ndarray]], out_act: str,
                        norm: Mapping[str, Any], metadata: Mapping[str, Any],
                        hyperparams: Mapping[str, Any] | None) -> None:
    """``policy.npz``, ``normalization.npz``, ``policy.json`` (and ``hyperparams.yml``)
    into the fresh directory ``d``; the JSON pins the two npz files by sha256."""
    import yaml

    weights = {}
    for name, w, b in linears:
        weights[f"{name}.weight"], weights[f"{name}.bias"] = w, b
    wbytes = _npz_bytes(**weights)
    nbytes = _npz_bytes(mean=np.asarray(norm["mean"], dtype=np.float64),
                        var=np.asarray(norm["var"], dtype=np.float64),
                        count=np.float64(norm["count"]), clip_obs=np.float64(norm["clip_obs"]),
                        epsilon=np.float64(norm["epsilon"]),
                        metadata=np.array(json.dumps(dict(metadata), sort_keys=True,
                                                     default=str)))
    desc = _network_description(algo, activation, linears, out_act)
    desc["sha256"] = {WEIGHTS_FILE: _sha256(wbytes), NORM_FILE: _sha256(nbytes)}
    (d / WEIGHTS_FILE).write_bytes(wbytes)
    (d / NORM_FILE).write_bytes(nbytes)
    if hyperparams is not None:
        (d / YAML_FILE).write_text(yaml.safe_dump(
            {metadata.get("env_id", "env"): dict(hyperparams)}, sort_keys=True))
    (d / NETWORK_FILE).write_text(json.dumps(desc, indent=1, sort_keys=True) + "\n")
    # Refuse to leave behind a policy the loader would refuse (e.g. NaN weights).
    load_normalization(d / NORM_FILE)
    _load_network(d, algo, _obs_size(metadata), int(metadata["n_knots"]))


def save_policy(model, obs_rms, clip_obs: float, epsilon: float, out: str | os.PathLike,
                metadata: Mapping[str, Any], hyperparams: Mapping[str, Any] | None = None,
                sb3_zip: bool = True) -> Path:
    """Write the policy directory ``out`` (see the module docstring) as one.

    The files are written into a temporary directory, fsynced and renamed onto
    ``out`` together (:func:`lpbf_env.io.atomic_dir`): a writer that dies leaves the
    previous policy whole, never a model of one save beside statistics of another.

    :param sb3_zip: also write SB3's ``model.zip`` (for resuming training).
    """
    meta = dict(metadata)
    meta.setdefault("saved_utc", _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"))
    activation, linears, out_act = _sb3_layers(model)
    norm = {"mean": obs_rms.mean, "var": obs_rms.var, "count": obs_rms.count,
            "clip_obs": clip_obs, "epsilon": epsilon}
    with atomic_dir(out) as d:
        _write_policy_files(d, str(meta["algo"]), activation, linears, out_act, norm, meta,
                            hyperparams)
        if sb3_zip:
            model.save(d / MODEL_FILE)
    return Path(out)


def _policy_dir(path: str | os.PathLike) -> Path:
    """The policy directory of ``path`` (the directory or one of its files)."""
    p = Path(path)
    if p.is_dir():
        return p
    if p.name in (NETWORK_FILE, WEIGHTS_FILE, NORM_FILE, MODEL_FILE):
        return p.parent
    if not p.exists():
        raise FileNotFoundError(f"policy directory {p} not found")
    raise ValueError(f"policy path {p} must be a policy directory or one of its files "
                     f"({NETWORK_FILE}, {WEIGHTS_FILE}, {NORM_FILE}, {MODEL_FILE})")


def _layout_error(path: Path, field: str, value: Any, want: str) -> ValueError:
    return ValueError(f"{path}: field {field!r} = {value!r}; expected {want}")


def _load_network(d: Path, algo: str, n_obs: int, n_act: int
                  ) -> tuple[str, list[tuple[np.ndarray, np.ndarray]], str, dict[str, Any]]:
    """Read and check ``policy.json`` and ``policy.npz`` of the directory ``d``.

    The description must be the expected layout: format and version, ``algo``,
    ``obs_size`` = ``n_obs``, ``action_size`` = ``n_act``, an activation in
    {relu, tanh}, the output activation of the algorithm (SAC tanh, PPO identity),
    layers whose sizes chain from the input to the output; the weights file must
    hold exactly ``<name>.weight`` (out, in) and ``<name>.bias`` (out,) of every layer,
    finite, of the stated dtype, and have the sha256 the description records.

    :return: activation, ``[(W, b), ...]`` (float64), output activation, description.
    """
    jpath, wpath = d / NETWORK_FILE, d / WEIGHTS_FILE
    if not jpath.is_file():
        hint = (f"; {d} holds only an SB3 {MODEL_FILE}, a pickle that RLAgent reads only with "
                "trusted=True (trusted files only), or convert it with "
                "agents.rl.convert_policy") if (d / MODEL_FILE).is_file() else ""
        raise FileNotFoundError(f"network description {jpath} not found; a policy directory "
                                f"holds {NETWORK_FILE}, {WEIGHTS_FILE} and {NORM_FILE} (train "
                                f"one with `python scripts/run/train_rl.py`){hint}")
    try:
        desc = json.loads(_read_bytes(jpath, "network description", MAX_JSON_BYTES))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{jpath} is not valid JSON ({exc})") from exc
    if not isinstance(desc, dict):
        raise ValueError(f"{jpath}: the network description must be a JSON object")
    unknown = sorted(set(desc) - set(_DESC_KEYS))
    if unknown:
        raise _layout_error(jpath, unknown[0], desc[unknown[0]], "no such field")
    for key in _DESC_KEYS:
        if key not in desc and key not in ("forward", "source"):
            raise ValueError(f"{jpath}: the network description has no field {key!r}")
    expect = {"format": (POLICY_FORMAT, repr(POLICY_FORMAT)),
              "version": (POLICY_VERSION, str(POLICY_VERSION)),
              "algo": (algo, f"{algo!r} (the metadata's algorithm)"),
              "obs_size": (n_obs, f"{n_obs} (the policy input of the metadata)"),
              "action_size": (n_act, f"{n_act} (n_knots of the metadata)"),
              "output_activation": (_OUTPUT_ACT[algo], f"{_OUTPUT_ACT[algo]!r} for {algo}")}
    for key, (want, text) in expect.items():
        if desc[key] != want or isinstance(desc[key], bool):
            raise _layout_error(jpath, key, desc[key], text)
    if desc["activation"] not in ("relu", "tanh"):
        raise _layout_error(jpath, "activation", desc["activation"], "'relu' or 'tanh'")
    if desc["dtype"] not in ("float32", "float64"):
        raise _layout_error(jpath, "dtype", desc["dtype"], "'float32' or 'float64'")
    layers = desc["layers"]
    if not isinstance(layers, list) or not 1 <= len(layers) <= 16:
        raise _layout_error(jpath, "layers", layers, "a list of 1 to 16 layers")
    names: list[str] = []
    width = n_obs
    for i, layer in enumerate(layers):
        field = f"layers[{i}]"
        if not isinstance(layer, dict) or set(layer) != {"name", "in", "out"}:
            raise _layout_error(jpath, field, layer, "{'name': str, 'in': int, 'out': int}")
        name = layer["name"]
        if not isinstance(name, str) or not _NAME.fullmatch(name) or name in names:
            raise _layout_error(jpath, f"{field}.name", name,
                                "a unique name of letters, digits, '_' and '.'")
        if layer["in"] != width or isinstance(layer["in"], bool):
            raise _layout_error(jpath, f"{field}.in", layer["in"],
                                f"{width} (the previous layer's output)")
        out = layer["out"]
        last = i == len(layers) - 1
        if (isinstance(out, bool) or not isinstance(out, int) or not 1 <= out <= MAX_WIDTH
                or (last and out != n_act)):
            raise _layout_error(jpath, f"{field}.out", out, f"{n_act} (action_size)" if last
                                else f"an integer in [1, {MAX_WIDTH}]")
        names.append(name)
        width = out
    entries = [f"{n}.{part}" for n in names for part in ("weight", "bias")]
    arrays, digest = _read_npz(wpath, "policy weights", entries)
    linears = []
    for layer in layers:
        w, b = arrays[f"{layer['name']}.weight"], arrays[f"{layer['name']}.bias"]
        for entry, a, shape in ((f"{layer['name']}.weight", w, (layer["out"], layer["in"])),
                                (f"{layer['name']}.bias", b, (layer["out"],))):
            if a.shape != shape or a.dtype != np.dtype(desc["dtype"]):
                raise ValueError(f"{wpath}: entry {entry!r} has dtype {a.dtype} shape "
                                 f"{a.shape}; {NETWORK_FILE} says {desc['dtype']} {shape}")
            if not np.all(np.isfinite(a)):
                raise ValueError(f"{wpath}: entry {entry!r} holds non-finite values")
        linears.append((w.astype(np.float64), b.astype(np.float64)))
    sums = desc["sha256"]
    if not isinstance(sums, dict) or set(sums) != {WEIGHTS_FILE, NORM_FILE}:
        raise _layout_error(jpath, "sha256", sums, f"the sha256 of {WEIGHTS_FILE} and {NORM_FILE}")
    if sums[WEIGHTS_FILE] != digest:
        raise ValueError(f"{wpath}: sha256 {digest[:12]}... differs from the one in {jpath} "
                         f"({str(sums[WEIGHTS_FILE])[:12]}...): the files are not from one save")
    return desc["activation"], linears, desc["output_activation"], desc


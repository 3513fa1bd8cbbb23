"""Atomic, self-describing training checkpoints.

Layout of ``<run_dir>/checkpoints/step_00001000/``::

    weights.safetensors   every trained module (safetensors ``save_model``: shared tensors stored once)
    ema.safetensors       the EMA copy of the policy model (when EMA is on)
    state.pt              LR scheduler, grad scaler, EMA counter, RNG states (python, numpy, torch, cuda),
                          batch-source state, step - loaded with ``torch.load(weights_only=True)``
    optimizer.pt          the optimiser state (AdamW moments: twice the weights' size), newest checkpoint only
    meta.json             agent name, step, config fingerprint, fingerprinted fields, full resolved config

A checkpoint is written into a hidden temp directory and renamed into place with ``os.replace``, so a process
killed at any moment leaves either the previous checkpoints or the new complete one, never a partial one. Only
the newest ``keep`` checkpoints are kept, and only the newest keeps ``optimizer.pt``: a resume uses the newest
intact checkpoint, so the older ones are fallbacks (and weights for inference) at half the size. A write that
fails (a full disk) removes its temp directory and raises :class:`CheckpointWriteError`, naming the newest
checkpoint on disk, which is untouched.

Loading checks the agent name and the config fingerprint first and raises :class:`CheckpointMismatchError`
naming what differs (e.g. ``train.lr: 0.0001 in checkpoint, 0.0003 now``) before touching any weights. Then every
file is read and checked (readable, complete, finite tensors) before any module is changed: a damaged file raises
:class:`CheckpointCorruptError` naming it, and :meth:`CheckpointManager.load_newest` falls back to the newest
intact checkpoint, saying which it skipped and why. A fallback has no optimiser state; the trainer then resumes
with fresh AdamW moments and says so (``Trainer.resume``).

A module whose parameter layout changed between versions (the UNet's conv kernels, trimmed for a short horizon)
defines ``adapt_saved_tensor(name, tensor)``: ``load_state_dict`` uses it for the weights (raw and EMA) and
:func:`fit_optimizer_state` for the optimiser moments saved in the other layout, so both layouts resume.
"""
from __future__ import annotations

import json
import os
import random
import re
import shutil
import sys
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from agents.training.config import config_fingerprint, config_to_dict, fingerprint_defaults, fingerprint_items
from agents.training.user_errors import RunFailure, UserError, is_disk_full
from envs.cache_files import remove_dead_temp_folders

__all__ = [
    "CheckpointCorruptError",
    "CheckpointManager",
    "CheckpointMismatchError",
    "CheckpointWriteError",
    "NoCheckpointError",
    "capture_rng_state",
    "fit_optimizer_state",
    "load_weights",
    "read_checkpoint_meta",
    "restore_rng_state",
]

_STEP_DIR = re.compile(r"^step_(\d{8,})$")
OPTIMIZER_FILE = "optimizer.pt"  # the ``optimizer`` entry of a saved state, kept in the newest checkpoint only


class CheckpointMismatchError(UserError, ValueError):
    """The checkpoint belongs to another agent or was trained under an incompatible config."""


class CheckpointCorruptError(UserError, ValueError):
    """A checkpoint file is missing, truncated, unreadable or holds non-finite weights; the message names it."""


class NoCheckpointError(UserError, FileNotFoundError):
    """A resume was asked for but the run dir holds no checkpoint."""


class CheckpointWriteError(RunFailure):
    """A checkpoint could not be written (e.g. the disk is full); nothing of it was kept, older ones are intact."""


def _read_file(file: Path, reader):
    """``reader(file)``, with any failure to read it turned into a :class:`CheckpointCorruptError` naming it."""
    if not file.is_file():
        raise CheckpointCorruptError(f"checkpoint file {file} is missing")
    try:
        return reader(file)
    except Exception as err:  # whatever the reader raises, the file is unusable
        raise CheckpointCorruptError(
            f"checkpoint file {file} is damaged ({type(err).__name__}: {' '.join(str(err).split())})") from err


def read_tensors(file: Path) -> dict[str, torch.Tensor]:
    """All tensors of a ``.safetensors`` file, refusing a damaged file or NaN/Inf values (named in the error)."""
    from safetensors.torch import load_file

    tensors = _read_file(Path(file), lambda f: load_file(str(f)))
    _check_finite(file, tensors)
    return tensors


def read_state(file: Path, map_location: str | torch.device = "cpu") -> Any:
    """A ``.pt`` file of the checkpoint (``weights_only=True``), refusing a damaged file or NaN/Inf tensors."""
    state = _read_file(Path(file), lambda f: torch.load(f, map_location=map_location, weights_only=True))
    _check_finite(file, _tensor_leaves(state))
    return state


def _tensor_leaves(obj: Any, prefix: str = "") -> dict[str, torch.Tensor]:
    """``{dotted path: tensor}`` of every tensor inside nested dicts / lists / tuples."""
    if isinstance(obj, torch.Tensor):
        return {prefix or "<root>": obj}
    items = obj.items() if isinstance(obj, Mapping) else enumerate(obj) if isinstance(obj, (list, tuple)) else ()
    out: dict[str, torch.Tensor] = {}
    for key, value in items:
        out.update(_tensor_leaves(value, f"{prefix}.{key}" if prefix else str(key)))
    return out


def _check_finite(file: Path, tensors: Mapping[str, torch.Tensor]) -> None:
    bad = [k for k, t in tensors.items() if t.is_floating_point() and not bool(torch.isfinite(t).all())]
    if bad:
        raise CheckpointCorruptError(
            f"checkpoint file {file} holds NaN/Inf values in {len(bad)} tensor(s), e.g. {sorted(bad)[:3]}")


# ---------------------------------------------------------------------------------------------------------------
# RNG state (all plain tensors / ints / lists so state.pt loads with weights_only=True)
# ---------------------------------------------------------------------------------------------------------------

def capture_rng_state() -> dict[str, Any]:
    """Snapshot of python, numpy, torch-CPU and every CUDA generator."""
    np_state = np.random.get_state(legacy=False)
    return {
        "python": random.getstate(),
        "numpy": {
            "bit_generator": np_state["bit_generator"],
            "key": torch.from_numpy(np.asarray(np_state["state"]["key"], dtype=np.int64)),
            "pos": int(np_state["state"]["pos"]),
            "has_gauss": int(np_state["has_gauss"]),
            "gauss": float(np_state["gauss"]),
        },
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
    }


def restore_rng_state(state: Mapping[str, Any]) -> None:
    """Inverse of :func:`capture_rng_state`."""
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))
    n = state["numpy"]
    np.random.set_state({
        "bit_generator": n["bit_generator"],
        "state": {"key": n["key"].numpy().astype(np.uint32), "pos": n["pos"]},
        "has_gauss": n["has_gauss"],
        "gauss": n["gauss"],
    })
    torch.set_rng_state(state["torch"])
    if state["cuda"] and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


# ---------------------------------------------------------------------------------------------------------------
# Optimiser state saved in another parameter layout
# ---------------------------------------------------------------------------------------------------------------

def fit_optimizer_state(saved: Mapping[str, Any], optimizer: torch.optim.Optimizer, modules: nn.Module,
                        source: str | Path = "the checkpoint") -> dict[str, Any]:
    """``saved`` (an ``optimizer.state_dict()``) with every per-parameter tensor shaped like its parameter but of
    another shape (e.g. AdamW's ``exp_avg`` / ``exp_avg_sq`` of a full-layout conv kernel, now trimmed) passed
    through the owning module's ``adapt_saved_tensor(name, tensor)``.

    Parameters are matched by position, as ``Optimizer.load_state_dict`` does (a different group layout is left to
    its error). A moment that still does not fit its parameter raises :class:`CheckpointMismatchError` naming it,
    instead of loading silently and failing (or worse, broadcasting) at the next step.
    """
    saved_ids = [i for group in saved.get("param_groups", []) for i in group["params"]]
    params = [p for group in optimizer.param_groups for p in group["params"]]
    if len(saved_ids) != len(params) or not saved.get("state"):
        return dict(saved)
    owners = {id(p): (module, name) for module in modules.modules() for name, p in module.named_parameters(
        recurse=False)}
    names: dict[int, str] = {}
    for name, p in modules.named_parameters(remove_duplicate=False):
        names.setdefault(id(p), name)
    state = dict(saved["state"])
    for saved_id, param in zip(saved_ids, params):
        entry = state.get(saved_id)
        if entry is None:
            continue
        fitted = dict(entry)
        for key, value in entry.items():
            if not (isinstance(value, torch.Tensor) and value.ndim == param.ndim and value.ndim > 0
                    and value.shape != param.shape):
                continue
            module, name = owners.get(id(param), (None, None))
            adapt = getattr(module, "adapt_saved_tensor", None)
            if adapt is not None:
                value = adapt(name, value)
            if value.shape != param.shape:
                raise CheckpointMismatchError(
                    f"{source} holds optimiser state {key!r} of shape {tuple(entry[key].shape)} for parameter "
                    f"{names.get(id(param), '<unnamed>')!r}, which now has shape {tuple(param.shape)}: the model "
                    "was built differently; resume with the original model config or start a new run dir")
            fitted[key] = value
        state[saved_id] = fitted
    return dict(saved, state=state)


# ---------------------------------------------------------------------------------------------------------------
# Manager
# ---------------------------------------------------------------------------------------------------------------

def _is_write_error(err: BaseException) -> bool:
    """An ``OSError``, or safetensors' error for one (its writer is Rust: ``SafetensorError: ... os error 28``)."""
    from safetensors import SafetensorError

    return isinstance(err, (OSError, SafetensorError))


def _is_disk_full(err: BaseException) -> bool:
    return is_disk_full(err) or "os error 28" in str(err) or "No space left" in str(err)


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _fsync_file(path: Path) -> None:
    with open(path, "rb") as f:
        os.fsync(f.fileno())


def read_checkpoint_meta(path: str | Path) -> dict[str, Any]:
    """The ``meta.json`` of a checkpoint directory (unreadable JSON is a :class:`CheckpointCorruptError`)."""
    meta = Path(path) / "meta.json"
    if not meta.exists():
        raise FileNotFoundError(f"{path} is not a checkpoint directory (no meta.json)")
    data = _read_file(meta, lambda f: json.loads(f.read_text()))
    if not isinstance(data, dict):
        raise CheckpointCorruptError(f"checkpoint file {meta} is damaged (not a JSON object)")
    return data


class CheckpointManager:
    """Writes, lists, prunes and verifies the checkpoints of one run.

    Args:
        directory: where ``step_XXXXXXXX`` folders live (the trainer uses ``<run_dir>/checkpoints``).
        agent: agent name stored in every checkpoint and required to match on load.
        config: the resolved run config (a dataclass); its fingerprint must match on load.
        keep: how many of the newest checkpoints to keep.
    """

    def __init__(self, directory: str | Path, agent: str, config: Any = None, keep: int = 3) -> None:
        if keep < 1:
            raise ValueError(f"keep must be >= 1, got {keep}")
        self.directory = Path(directory)
        self.agent = agent
        self.config = config
        self.keep = keep
        self._remove_stale_temp_dirs()

    # -- listing ------------------------------------------------------------------------------------------------
    def checkpoints(self) -> list[Path]:
        """Complete checkpoints, oldest first."""
        if not self.directory.exists():
            return []
        found = [(int(m.group(1)), p) for p in self.directory.iterdir()
                 if (m := _STEP_DIR.match(p.name)) and (p / "meta.json").exists()]
        return [p for _, p in sorted(found)]

    def latest(self) -> Path | None:
        ckpts = self.checkpoints()
        return ckpts[-1] if ckpts else None

    def _remove_stale_temp_dirs(self) -> None:
        """Drop the temp dirs of writers killed mid-write; a live writer's (another process reading this run,
        e.g. an evaluation script) is left alone."""
        remove_dead_temp_folders(self.directory)

    # -- saving -------------------------------------------------------------------------------------------------
    def save(self, step: int, modules: nn.Module, state: Mapping[str, Any], ema_model: nn.Module | None = None,
             extra_meta: Mapping[str, Any] | None = None) -> Path:
        """Write checkpoint ``step`` atomically, prune old ones and drop the optimiser state of the others (the
        ``optimizer`` entry of ``state`` goes to ``optimizer.pt``); returns its directory. A failed write (a full
        disk) leaves no trace and raises :class:`CheckpointWriteError`."""
        final = self.directory / f"step_{step:08d}"
        tmp = self.directory / f".tmp-{final.name}-{os.getpid()}"
        try:
            self._write(tmp, final, step, modules, state, ema_model, extra_meta)
        except BaseException as err:
            shutil.rmtree(tmp, ignore_errors=True)
            if not _is_write_error(err):
                raise
            latest = self.latest()
            full = _is_disk_full(err)
            what = "the disk is full" if full else f"{type(err).__name__}: {' '.join(str(err).split())}"
            raise CheckpointWriteError(
                f"could not write checkpoint {final.name} in {self.directory} ({what}); nothing of it was kept, "
                + (f"the newest checkpoint on disk, {latest.name}, is intact" if latest is not None
                   else "and there is no earlier checkpoint")
                + f". {'Free some space' if full else 'Fix that'}, then resume with --resume") from err
        self._prune()
        self._drop_optimizer_states(keep=final)
        return final

    def _write(self, tmp: Path, final: Path, step: int, modules: nn.Module, state: Mapping[str, Any],
               ema_model: nn.Module | None, extra_meta: Mapping[str, Any] | None) -> None:
        from safetensors.torch import save_model

        self.directory.mkdir(parents=True, exist_ok=True)
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir()
        save_model(modules, str(tmp / "weights.safetensors"))
        if ema_model is not None:
            save_model(ema_model, str(tmp / "ema.safetensors"))
        state = dict(state, step=step)
        optimizer = state.pop("optimizer", None)
        torch.save(state, tmp / "state.pt")
        if optimizer is not None:
            torch.save(optimizer, tmp / OPTIMIZER_FILE)
        meta = {
            "agent": self.agent,
            "step": step,
            "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
            "torch": torch.__version__,
            "has_ema": ema_model is not None,
            **(dict(extra_meta) if extra_meta else {}),
        }
        if self.config is not None:
            meta["fingerprint"] = config_fingerprint(self.config)
            meta["fingerprint_items"] = fingerprint_items(self.config)
            meta["config"] = config_to_dict(self.config)
        (tmp / "meta.json").write_text(json.dumps(meta, indent=2) + "\n")
        for f in tmp.iterdir():
            _fsync_file(f)
        _fsync_dir(tmp)
        if final.exists():  # re-writing the same step (e.g. a resumed run's final checkpoint): swap atomically
            trash = self.directory / f".tmp-old-{final.name}-{os.getpid()}"
            os.replace(final, trash)
            os.replace(tmp, final)
            shutil.rmtree(trash, ignore_errors=True)
        else:
            os.replace(tmp, final)
        _fsync_dir(self.directory)

    def _prune(self) -> None:
        for old in self.checkpoints()[: -self.keep]:
            shutil.rmtree(old, ignore_errors=True)

    def _drop_optimizer_states(self, keep: Path) -> None:
        """Delete ``optimizer.pt`` of every checkpoint but ``keep`` (the one just written, which a resume uses)."""
        for path in self.checkpoints():
            if path != keep:
                (path / OPTIMIZER_FILE).unlink(missing_ok=True)

    # -- loading ------------------------------------------------------------------------------------------------
    def verify(self, path: str | Path) -> dict[str, Any]:
        """Check agent name and config fingerprint; returns the meta. Raises CheckpointMismatchError."""
        meta = read_checkpoint_meta(path)
        if meta.get("agent") != self.agent:
            raise CheckpointMismatchError(
                f"checkpoint {path} was written by agent {meta.get('agent')!r}, but this run is agent "
                f"{self.agent!r}; point --run_dir at a run of {self.agent!r} or start a new run dir")
        if (self.config is not None and "fingerprint" in meta
                and meta["fingerprint"] != config_fingerprint(self.config)):
            now = fingerprint_items(self.config)
            then = meta.get("fingerprint_items", {})
            defaults = fingerprint_defaults(self.config)
            # a field added since the checkpoint was written, at its default, computes what the old code did
            diffs = [f"{k}: {then.get(k, '<absent>')!r} in checkpoint, {now.get(k, '<absent>')!r} now"
                     for k in sorted(set(now) | set(then)) if then.get(k, "<absent>") != now.get(k, "<absent>")
                     and not (k not in then and k in defaults and now[k] == defaults[k])]
            if then and not diffs:
                return meta
            raise CheckpointMismatchError(
                f"checkpoint {path} was trained under a different config; differing fields: "
                + ("; ".join(diffs) or "(fingerprint differs)")
                + ". Resume with the original values or start a new run dir.")
        return meta

    def load(self, path: str | Path, modules: nn.Module, ema_model: nn.Module | None = None,
             map_location: str | torch.device = "cpu", optimizer: torch.optim.Optimizer | None = None
             ) -> dict[str, Any]:
        """Verify, read and check every file, then load weights into ``modules`` (and ``ema_model``) and return the
        ``state.pt`` dict, with ``optimizer`` from ``optimizer.pt`` when the checkpoint kept it (absent otherwise).
        A damaged file raises :class:`CheckpointCorruptError` before any module is changed. With ``optimizer``
        (over parameters of ``modules``) the returned optimiser state is fitted to its parameters' layout
        (:func:`fit_optimizer_state`); it is not loaded into it."""
        from safetensors.torch import load_model

        path = Path(path)
        meta = self.verify(path)
        if ema_model is not None and not meta.get("has_ema", False):
            raise CheckpointMismatchError(f"checkpoint {path} has no EMA weights but this run uses EMA")
        files = [path / "weights.safetensors"] + ([path / "ema.safetensors"] if ema_model is not None else [])
        for file in files:
            read_tensors(file)  # the check; safetensors' load_model below restores tensors shared by several names
        state = read_state(path / "state.pt", map_location)
        if (path / OPTIMIZER_FILE).exists():  # checkpoints of older rl4d versions keep it inside state.pt
            state["optimizer"] = read_state(path / OPTIMIZER_FILE, map_location)
        if optimizer is not None and "optimizer" in state:
            state["optimizer"] = fit_optimizer_state(state["optimizer"], optimizer, modules, path / OPTIMIZER_FILE)
        load_model(modules, str(files[0]), strict=True)
        if ema_model is not None:
            load_model(ema_model, str(files[1]), strict=True)
        return state

    def load_newest(self, modules: nn.Module, ema_model: nn.Module | None = None,
                    map_location: str | torch.device = "cpu", optimizer: torch.optim.Optimizer | None = None
                    ) -> tuple[Path | None, dict[str, Any] | None]:
        """Load the newest intact checkpoint: ``(path, state)``, or ``(None, None)`` when there is none.

        Damaged checkpoints are skipped newest first, each reported on stderr with the reason; when every one is
        damaged, :class:`CheckpointCorruptError` lists them. A config or agent mismatch is never skipped."""
        skipped = []
        for path in reversed(self.checkpoints()):
            try:
                return path, self.load(path, modules, ema_model=ema_model, map_location=map_location,
                                       optimizer=optimizer)
            except CheckpointCorruptError as err:
                print(f"[rl4d] skipping damaged checkpoint {path.name}: {err}", file=sys.stderr, flush=True)
                skipped.append(path.name)
        if skipped:
            raise CheckpointCorruptError(
                f"every checkpoint in {self.directory} is damaged ({', '.join(skipped)}); nothing to resume from")
        return None, None

    def verify_newest(self) -> Path:
        """The newest checkpoint whose ``meta.json`` reads, after checking its agent and config fingerprint; a
        cheap check (no weights read) for before a resumed run writes anything. Raises
        :class:`NoCheckpointError` when there is none, :class:`CheckpointMismatchError` on a mismatch."""
        for path in reversed(self.checkpoints()):
            try:
                self.verify(path)
            except CheckpointCorruptError:
                continue  # load_newest reports and skips it
            return path
        raise NoCheckpointError(
            f"nothing to resume: {self.directory} holds no checkpoint; start the run without --resume (add "
            "--overwrite to move its old files aside) or point --run_dir at the run to continue")


def saved_state(checkpoint: str | Path, prefix: str) -> dict[str, torch.Tensor]:
    """The entries of a checkpoint's ``weights.safetensors`` under ``prefix`` (``"model."``: the policy, ``"loss."``:
    the loss modules), prefix removed, tied tensors (stored once, the other names in the file's metadata) under
    every name they have."""
    from safetensors import safe_open

    file = Path(checkpoint) / "weights.safetensors"
    tensors = read_tensors(file)
    with safe_open(str(file), "pt") as f:
        aliases = f.metadata() or {}  # dropped duplicate name -> kept name (tied tensors stored once)
    wanted = [k for k in set(tensors) | set(aliases) if k.startswith(prefix)]
    return {k[len(prefix):]: tensors[k] if k in tensors else tensors[aliases[k]] for k in wanted}


def load_weights(path: str | Path, module: nn.Module, which: str = "ema", agent: str | None = None) -> dict:
    """Load a checkpoint's policy weights into ``module`` for inference.

    ``which="ema"`` reads ``ema.safetensors`` (the EMA copy of the model), ``"model"`` reads the raw model's
    entries of ``weights.safetensors``. ``path`` may be a checkpoint or a run dir (its newest checkpoint is used).
    Returns the checkpoint meta.
    """
    from safetensors.torch import load_model

    path = Path(path)
    if not (path / "meta.json").exists():
        latest = CheckpointManager(path / "checkpoints", agent or "").latest()
        if latest is None:
            raise FileNotFoundError(f"no checkpoint in {path} (expected meta.json or checkpoints/step_*)")
        path = latest
    meta = read_checkpoint_meta(path)
    if agent is not None and meta.get("agent") != agent:
        raise CheckpointMismatchError(f"checkpoint {path} is agent {meta.get('agent')!r}, expected {agent!r}")
    if which == "ema":
        if not meta.get("has_ema"):
            raise FileNotFoundError(f"checkpoint {path} has no EMA weights; use which='model'")
        read_tensors(path / "ema.safetensors")
        load_model(module, str(path / "ema.safetensors"), strict=True)
    elif which == "model":
        module.load_state_dict(saved_state(path, "model."), strict=True)
    else:
        raise ValueError(f"which must be 'ema' or 'model', got {which!r}")
    return meta

"""The supervised/RL hybrid of seed 001 (section 7, Fig. 8): GARIC plus a background SLN.

"An extra component, the Supervised Learning Network (SLN), is added to the GARIC architecture...
It is trained by (supervised) back-propagation, initially using the dataset collected as described
in Section 4. However, as and when RL discovers a 'good' action, this is added to the training set
for background supervised learning. Specifically, when t_ok reaches 3 s, it is assumed that
gripping is successful; input-output data recorded over this interval are then concatenated onto
the labeled training set." When a retraining finishes, "any ASN weight which is within 5 % of the
corresponding SLN weight is overwritten by the latter value".

Retraining runs in a separate process (a Python thread would share the interpreter lock with the
17 ms loop and could delay it by a whole switch interval); closing the learner terminates it. In
real time its result is applied at the first tick after it is ready; with ``deterministic=True``
(lockstep) it is applied exactly ``apply_after_steps`` steps after it was started, waiting for it
if need be, so that a lockstep run is reproducible.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import threading
from multiprocessing.connection import Connection
from typing import Any, Literal, overload

import numpy as np

from learners.fuzzy import NeurofuzzyNetwork, train_supervised
from learners.garic import GARIC, overwrite_within


def retrain(
    weights: np.ndarray,
    structure: dict[str, Any],
    inputs: np.ndarray,
    targets: np.ndarray,
    lr: float,
    momentum: float,
    max_epochs: int,
    seed: int,
    fast: bool = False,
) -> tuple[np.ndarray, int, float]:
    """Train an SLN copy from ``weights`` on (inputs, targets); runs in the worker process, with
    the network's kernels compiled if ``fast`` (the core of the learner that sent the job: the
    same numbers either way).

    Returns:
        (new weights, epochs run, final criterion value).
    """
    net = NeurofuzzyNetwork(
        structure["slip_centres"],
        structure["force_centres"],
        structure["output_centres"],
        output_width=structure["output_width"],
        weights=weights,
        fast=fast,
    )
    result = train_supervised(
        net, inputs, targets, lr=lr, momentum=momentum, max_epochs=max_epochs, rng=np.random.default_rng(seed)
    )
    return net.w.copy(), result.epochs, result.mse_history[-1] if result.mse_history else float("nan")


def _serve(conn: Connection) -> None:
    """The worker process: retrain on each job received, send the result back, until EOF."""
    while True:
        try:
            job = conn.recv()
        except (EOFError, OSError):
            return
        conn.send(retrain(*job))


class _Worker:
    """One background process (spawned: never a fork of a process running a real-time loop)."""

    def __init__(self) -> None:
        ctx = multiprocessing.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._process = ctx.Process(target=_serve, args=(child,), name="hil-sln-retrain", daemon=True)
        self._process.start()
        child.close()
        self._sender: threading.Thread | None = None

    def submit(self, job: tuple[Any, ...]) -> None:
        """Send a job without blocking the caller: a dataset is hundreds of kB, more than a pipe
        holds, and the loop thread must not wait for the worker to read it (measured: 78 ms)."""
        self._sender = threading.Thread(target=self._send, args=(job,), name="hil-sln-send", daemon=True)
        self._sender.start()

    def _send(self, job: tuple[Any, ...]) -> None:
        with contextlib.suppress(OSError):  # stopped while sending: the job goes with the worker
            self._conn.send(job)

    @overload
    def result(self, *, block: Literal[True]) -> tuple[np.ndarray, int, float]: ...
    @overload
    def result(self, *, block: bool) -> tuple[np.ndarray, int, float] | None: ...
    def result(self, *, block: bool) -> tuple[np.ndarray, int, float] | None:
        """The finished retraining, or None if it is still running (``block=False``)."""
        if not block and not self._conn.poll():
            return None
        result: tuple[np.ndarray, int, float] = self._conn.recv()
        return result

    def stop(self) -> None:
        self._process.terminate()
        if self._sender is not None:
            self._sender.join(timeout=2.0)  # the terminated reader makes a pending send fail
        self._conn.close()
        self._process.join(timeout=2.0)
        if self._process.is_alive():
            self._process.kill()
            self._process.join(timeout=2.0)


class Hybrid(GARIC):
    """GARIC whose ASN is refreshed from an SLN trained in the background (seed 001 section 7).

    Args:
        asn: the neurofuzzy network acted with (seeded with the supervised rules in the paper).
        rng: search noise of the SAM and the order of retraining samples.
        dataset: the labelled (inputs (N, 2), targets (N,)) the SLN starts from.
        keep_ok_s: an OK spell this long makes its samples training data (3 s in the paper).
        tolerance: the overwrite rule's band (0.05 in the paper).
        lr, retrain_momentum, max_epochs: back-propagation settings of a retraining (0.5, 0.5).
        deterministic: apply each retraining exactly ``apply_after_steps`` steps after it started.
        apply_after_steps: see ``deterministic`` (the paper's retraining took 5-10 s: ~450 ticks).
        **garic: GARIC's own hyper-parameters.
    """

    kind = "hybrid"

    def __init__(
        self,
        asn: NeurofuzzyNetwork,
        rng: np.random.Generator,
        *,
        dataset: tuple[np.ndarray, np.ndarray],
        keep_ok_s: float = 3.0,
        tolerance: float = 0.05,
        lr: float = 0.5,
        retrain_momentum: float = 0.5,
        max_epochs: int = 50,
        deterministic: bool = False,
        apply_after_steps: int = 450,
        **garic: Any,
    ) -> None:
        super().__init__(asn, rng, **garic)
        inputs, targets = dataset
        self._inputs: list[np.ndarray] = [np.asarray(inputs, dtype=float).reshape(-1, 2)]
        self._targets: list[np.ndarray] = [np.asarray(targets, dtype=float).reshape(-1)]
        self.keep_ok_s = float(keep_ok_s)
        self.tolerance = float(tolerance)
        self.lr = float(lr)
        self.retrain_momentum = float(retrain_momentum)
        self.max_epochs = int(max_epochs)
        self.deterministic = bool(deterministic)
        self.apply_after_steps = int(apply_after_steps)
        self.sln_w = asn.w.copy()
        self._structure = {  # the SLN's: the ASN's terms (the worker builds its network from it)
            "slip_centres": asn.slip_centres,
            "force_centres": asn.force_centres,
            "output_centres": asn.output_centres,
            "output_width": asn.output_width,
        }
        self._ok_samples: list[tuple[float, float, float]] = []
        self._ok_time = 0.0
        self._kept_this_spell = False
        # Started now, not at the first retraining: spawning an interpreter takes tens of ms, which
        # inside a tick would overrun the 17 ms period (measured: a 24.8 ms tick).
        self._worker: _Worker | None = _Worker()
        self._job: bool | None = None
        self._started_step = 0
        self.steps = 0
        self.retrainings = 0
        self.overwritten = 0
        self.samples_added = 0
        self.events: list[dict[str, Any]] = []

    # -- what the task tells the hybrid ----------------------------------------------------------
    def observe(self, mdp_state: str, time_in_state_s: float) -> None:
        """The MDP state after the last action and how long it has lasted (from the task)."""
        if mdp_state != "ok":
            self._ok_samples.clear()
            self._kept_this_spell = False
            return
        self._ok_time = time_in_state_s
        if not self._kept_this_spell and time_in_state_s >= self.keep_ok_s and self._ok_samples:
            # "when t_ok reaches 3 s ... data recorded over this interval are concatenated"
            data = np.array(self._ok_samples)
            self._inputs.append(data[:, :2])
            self._targets.append(data[:, 2])
            self.samples_added += len(data)
            self._kept_this_spell = True
            self._ok_samples.clear()
            self._start_retraining()

    # -- the learner contract --------------------------------------------------------------------
    def act(self, x: np.ndarray) -> np.ndarray:
        action = super().act(x)
        self._ok_samples.append((float(x[0]), float(x[1]), float(action[0])))
        return action

    def learn(self, reinforcement: float, x_next: np.ndarray, failure: bool) -> None:
        super().learn(reinforcement, x_next, failure)
        self.steps += 1
        self._collect()

    def _start_retraining(self) -> None:
        if self._job is not None:
            return  # one at a time; the new samples wait for the next spell
        if self._worker is None:
            self._worker = _Worker()  # only after a close(): the constructor starts one
        inputs = np.concatenate(self._inputs)
        targets = np.concatenate(self._targets)
        seed = int(self.rng.integers(2**31))
        self._worker.submit(
            (
                self.sln_w.copy(),
                self._structure,
                inputs,
                targets,
                self.lr,
                self.retrain_momentum,
                self.max_epochs,
                seed,
                self._fast,
            )
        )
        self._job = True
        self._started_step = self.steps

    def _collect(self) -> None:
        if self._job is None or self._worker is None:
            return
        result: tuple[np.ndarray, int, float] | None
        if self.deterministic:
            if self.steps - self._started_step < self.apply_after_steps:
                return
            result = self._worker.result(block=True)  # lockstep: wait, so a seed gives one run
        else:
            result = self._worker.result(block=False)
            if result is None:
                return
        self._job = None
        self.sln_w, epochs, criterion = result
        count = overwrite_within(self.asn.w, self.sln_w, self.tolerance)
        self.retrainings += 1
        self.overwritten += count
        self.events.append(
            {"step": self.steps, "epochs": epochs, "criterion": criterion, "overwritten": count}
        )

    def background_busy(self) -> bool:
        """True while a retraining is running in the background process."""
        return self._job is not None

    def close(self) -> None:
        """Stop the background process at once, mid-retraining if need be (idempotent): the SLN
        can always be retrained; a daemon asked to stop must not wait for it."""
        if self._worker is not None:
            self._worker.stop()
            self._worker = None
        self._job = None

    def parameters(self) -> dict[str, np.ndarray]:
        return super().parameters() | {"sln_w": self.sln_w}

    def stats(self) -> dict[str, float]:
        return super().stats() | {
            "retrainings": float(self.retrainings),
            "overwritten": float(self.overwritten),
            "samples_added": float(self.samples_added),
        }

"""The student's policy evaluated locally with numpy, from the safetensors the
learner serves (``Learner.GetPolicy``): for clients that act without a round
trip (test episodes on a robot, a slow link), refreshed every few seconds."""

from __future__ import annotations

import json
import struct
import time

import grpc
import numpy as np

from .errors import from_rpc_error
from .credentials import Credentials, make_channel
from .v1 import ts2c_pb2 as pb
from .v1 import ts2c_pb2_grpc as pb_grpc

_DTYPES = {"F32": np.float32, "F64": np.float64}


def read_safetensors(data: bytes) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """The tensors and metadata of a safetensors file (8-byte header length,
    JSON header, raw little-endian data)."""
    (n,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8 : 8 + n])
    meta = header.pop("__metadata__", {}) or {}
    body = memoryview(data)[8 + n :]
    tensors = {}
    for name, t in header.items():
        if t["dtype"] not in _DTYPES:
            raise ValueError(f"tensor {name}: dtype {t['dtype']} is not supported")
        start, end = t["data_offsets"]
        array = np.frombuffer(body[start:end], dtype=np.dtype(_DTYPES[t["dtype"]]).newbyteorder("<"))
        tensors[name] = array.reshape(t["shape"])
    return tensors, meta


class Policy:
    """A squashed Gaussian policy: an MLP with ReLU hidden layers whose output
    rows are ``[mean; log_std]``; actions ``tanh(mean + std * noise)`` in [-1, 1]."""

    def __init__(self, weights: list[np.ndarray], biases: list[np.ndarray], log_std_min=-20.0, log_std_max=2.0):
        self.weights = [w.astype(np.float32) for w in weights]
        self.biases = [b.astype(np.float32) for b in biases]
        self.log_std_min = float(log_std_min)
        self.log_std_max = float(log_std_max)
        self.obs_dim = self.weights[0].shape[1]
        self.act_dim = self.weights[-1].shape[0] // 2

    @classmethod
    def from_safetensors(cls, data: bytes) -> "Policy":
        """The policy in ``policy.{l}.weight`` ([out, in]) / ``policy.{l}.bias``."""
        tensors, meta = read_safetensors(data)
        weights, biases = [], []
        layer = 0
        while f"policy.{layer}.weight" in tensors:
            weights.append(tensors[f"policy.{layer}.weight"])
            biases.append(tensors[f"policy.{layer}.bias"])
            layer += 1
        if not weights:
            raise ValueError("no policy.{l}.weight tensors in the file")
        return cls(
            weights,
            biases,
            float(meta.get("log_std_min", -20.0)),
            float(meta.get("log_std_max", 2.0)),
        )

    def _head(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x = np.asarray(obs, dtype=np.float32).reshape(-1, self.obs_dim)
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            x = x @ w.T + b
            if i + 1 < len(self.weights):
                x = np.maximum(x, 0.0)
        mean, log_std = x[:, : self.act_dim], x[:, self.act_dim :]
        return mean, np.clip(log_std, self.log_std_min, self.log_std_max)

    def gaussian(self, obs) -> tuple[np.ndarray, np.ndarray]:
        """The pre-tanh Gaussian per row of ``obs``: ``(mean, std)``, each
        [batch, act_dim] (what EGPO's switch reads of a teacher)."""
        mean, log_std = self._head(obs)
        return mean, np.exp(log_std)

    def deterministic(self, obs) -> np.ndarray:
        """``tanh(mean)`` per row of ``obs`` ([batch, act_dim])."""
        mean, _ = self._head(obs)
        return np.tanh(mean)

    def sample(self, obs, rng: np.random.Generator) -> np.ndarray:
        """``tanh(mean + std * noise)`` per row, noise from ``rng``."""
        mean, log_std = self._head(obs)
        return np.tanh(mean + np.exp(log_std) * rng.standard_normal(mean.shape).astype(np.float32))


class LocalPolicy:
    """The run's current student, fetched from the learner at ``url`` and
    fetched again when older than ``refresh_s`` seconds (only newer versions
    travel)."""

    def __init__(
        self,
        url: str,
        run_id: str,
        refresh_s: float = 5.0,
        timeout: float = 10.0,
        credentials: Credentials | None = None,
    ):
        self.run_id = run_id
        self.refresh_s = refresh_s
        self.timeout = timeout
        self._channel = make_channel(url, credentials)
        self._stub = pb_grpc.LearnerStub(self._channel)
        self.version = 0
        self.policy: Policy | None = None
        self._fetched_at = 0.0
        self.refresh(force=True)

    def refresh(self, force: bool = False) -> bool:
        """Fetches a newer version if one is there (at most every ``refresh_s``
        unless ``force``); whether the policy changed."""
        if not force and time.monotonic() - self._fetched_at < self.refresh_s:
            return False
        try:
            reply = self._stub.GetPolicy(
                pb.GetPolicyRequest(run_id=self.run_id, newer_than=self.version if self.policy else 0),
                timeout=self.timeout,
            )
        except grpc.RpcError as e:
            raise from_rpc_error(e) from None
        self._fetched_at = time.monotonic()
        if not reply.safetensors:
            return False
        self.policy = Policy.from_safetensors(reply.safetensors)
        self.version = reply.version
        return True

    def act(self, obs, deterministic: bool = True, rng: np.random.Generator | None = None) -> np.ndarray:
        """The student's action(s) at ``obs``, after a refresh when due."""
        self.refresh()
        assert self.policy is not None
        if deterministic:
            return self.policy.deterministic(obs)
        return self.policy.sample(obs, rng or np.random.default_rng())

    def close(self) -> None:
        self._channel.close()

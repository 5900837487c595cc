"""Client of the detarnet registration service over HTTP (standard library + numpy).

    from detarnet_client import Client
    answer = Client("http://127.0.0.1:8080").register(correspondences)   # [N, 6] or (source, target)
    if answer.valid:
        cloud.transform(answer.transformation)                            # 4x4, as Open3D takes it

The server's answer is documented by its own `/openapi.json`; this module turns it into numpy
arrays and turns error answers into `RegistrationError`, keeping the server's `error_type`.
"""

from __future__ import annotations

import json
import urllib.error
import urllib.request
from dataclasses import dataclass

import numpy as np

__all__ = ["Client", "Registration", "RegistrationError"]


class RegistrationError(Exception):
    """The server refused or failed a request: `status` (HTTP), `error_type` (stable, e.g.
    "invalid_input", "overloaded"), the server's message, and `retry_after` seconds where the
    server says a retry is worth it."""

    def __init__(self, status: int, error_type: str, message: str, retry_after: float | None = None):
        super().__init__(f"{status} {error_type}: {message}")
        self.status, self.error_type, self.message, self.retry_after = (
            status,
            error_type,
            message,
            retry_after,
        )


@dataclass(frozen=True)
class Registration:
    """One answer. `transformation` maps source points onto target points: y = R x + t."""

    transformation: np.ndarray  # [4, 4] float64
    rotation: np.ndarray  # [3, 3]
    translation: np.ndarray  # [3]
    inliers: np.ndarray  # indices into the correspondences, ascending
    inlier_probability: np.ndarray  # [N], the network's sigmoid(logit)
    inlier_ratio: float
    rmse: float | None
    valid: bool
    reason: str | None
    source: str  # "network" or "consensus": the hypothesis the answer came from
    model: dict
    timing_ms: dict
    logits: np.ndarray | None = None

    @classmethod
    def from_json(cls, answer: dict) -> Registration:
        return cls(
            transformation=np.array(answer["transform"], dtype=np.float64),
            rotation=np.array(answer["rotation"], dtype=np.float64),
            translation=np.array(answer["translation"], dtype=np.float64),
            inliers=np.array(answer["inliers"], dtype=np.int64),
            inlier_probability=np.array(answer["inlier_probability"], dtype=np.float32),
            inlier_ratio=float(answer["inlier_ratio"]),
            rmse=answer["rmse"],
            valid=bool(answer["valid"]),
            reason=answer["reason"],
            source=answer["source"],
            model=answer["model"],
            timing_ms=answer["timing_ms"],
            logits=None if answer.get("logits") is None else np.array(answer["logits"], dtype=np.float32),
        )


def correspondence_rows(correspondences, target=None) -> list[list[float]]:
    """[N, 6] rows (source xyz, target xyz) from an [N, 6] array, or from matched [N, 3] source
    and target arrays; anything array-like, Open3D's Vector3dVector included."""
    if target is None:
        rows = np.asarray(correspondences, dtype=np.float64)
        if rows.ndim != 2 or rows.shape[1] != 6:
            raise ValueError(f"correspondences must be [N, 6], got {rows.shape}")
    else:
        source, target = np.asarray(correspondences, np.float64), np.asarray(target, np.float64)
        if source.ndim != 2 or source.shape[1] != 3 or source.shape != target.shape:
            raise ValueError(f"source and target must both be [N, 3], got {source.shape} and {target.shape}")
        rows = np.concatenate([source, target], axis=1)
    return rows.tolist()


class Client:
    """A detarnet server at `url` (e.g. "http://127.0.0.1:8080")."""

    def __init__(self, url: str, timeout: float = 30.0):
        self.url, self.timeout = url.rstrip("/"), timeout

    def register(
        self,
        correspondences,
        target=None,
        *,
        model: str | None = None,
        estimator: str | None = None,
        inlier_threshold: float | None = None,
        refine: bool = False,
        return_logits: bool = False,
    ) -> Registration:
        """Registers one pair given as correspondences ([N, 6], or matched source and target
        [N, 3]). Options as the server's `/register`; unset ones take the server's defaults."""
        body = {"correspondences": correspondence_rows(correspondences, target)}
        options = {"model": model, "estimator": estimator, "inlier_threshold": inlier_threshold}
        body.update({k: v for k, v in options.items() if v is not None})
        if refine:
            body["refine"] = True
        if return_logits:
            body["return_logits"] = True
        return Registration.from_json(self._post("/register", body))

    def info(self) -> dict:
        """The server's models, limits and build (`GET /info`)."""
        return self._call(urllib.request.Request(self.url + "/info"))

    def ready(self) -> bool:
        """Whether the server takes work now (`GET /ready`)."""
        try:
            self._call(urllib.request.Request(self.url + "/ready"))
        except (RegistrationError, OSError):
            return False
        return True

    def _post(self, path: str, body: dict) -> dict:
        data = json.dumps(body).encode()
        headers = {"Content-Type": "application/json"}
        return self._call(urllib.request.Request(self.url + path, data=data, headers=headers, method="POST"))

    def _call(self, request: urllib.request.Request) -> dict:
        try:
            with urllib.request.urlopen(request, timeout=self.timeout) as response:
                return json.loads(response.read())
        except urllib.error.HTTPError as e:
            raw = e.read()
            try:
                error = json.loads(raw)
            except ValueError:
                error = {"error": raw.decode(errors="replace"), "error_type": "unknown"}
            retry = e.headers.get("Retry-After")
            raise RegistrationError(
                e.code,
                error.get("error_type", "unknown"),
                error.get("error", ""),
                float(retry) if retry else None,
            ) from None

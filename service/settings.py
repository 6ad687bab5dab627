"""Service settings (environment prefix ``CDDM_``), checked at start-up."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

# The registry shipped in the repository (students of the default pedestrian model).
SHIPPED_REGISTRY = Path(__file__).resolve().parent.parent / "registry"


class Settings(BaseSettings):
    """Every field can be set as ``CDDM_<NAME>`` (e.g. ``CDDM_HTTP_PORT=8080``)."""

    model_config = SettingsConfigDict(env_prefix="CDDM_", extra="ignore")

    registry: str = Field(default=str(SHIPPED_REGISTRY), description="registry path or file:// URI")
    # loopback unless asked: the image and the manifests set 0.0.0.0 themselves
    host: str = Field(default="127.0.0.1", description="address both front ends bind")
    http_port: int = Field(default=8000, ge=0, le=65535, description="REST port (0: ephemeral)")
    grpc_port: int = Field(default=50051, ge=0, le=65535, description="gRPC port (0: ephemeral)")
    grpc_max_receive_bytes: int = Field(
        default=4 * 1024 * 1024, ge=1024, description="largest gRPC request message"
    )
    grpc_max_send_bytes: int = Field(
        default=16 * 1024 * 1024, ge=1024, description="largest gRPC response message"
    )
    grpc_max_concurrent_streams: int = Field(
        default=256, ge=1, description="concurrent gRPC calls per connection"
    )
    default_model: str = Field(default="pedestrian", description="model used when none is named")
    max_agents: int = Field(default=64, ge=1, description="agents per request")
    max_samples: int = Field(default=256, ge=1, description="num_samples per request")
    max_body_bytes: int = Field(default=1_048_576, ge=1024, description="REST body limit")
    body_timeout_s: float = Field(
        default=10.0, gt=0.0, description="seconds for a REST body to arrive after its headers"
    )
    batch_window_ms: float = Field(
        default=1.0,
        ge=0.0,
        description="batching window, waited only when requests arrive closer together; 0 disables",
    )
    # The fused sampler reaches 96-99% of its peak agents/s from 8-32 agents per call
    # (docs/benchmarks.md, batch size); more only makes the requests queued behind wait.
    # One request's agents always go in one call, whatever this says.
    max_batch_agents: int = Field(default=32, ge=1, description="target agents per sampler call")
    queue_bound: int = Field(default=512, ge=1, description="queued requests before shedding")
    max_request_cost: int = Field(
        default=64 * 20 * 128,
        ge=1,
        description="agents x num_samples x steps of one request (a 64-agent scene at 20 "
        "samples and 128 steps); more is a 422",
    )
    # 0.6 s of queue + a request's own compute and transfer keeps admitted p99 under 1 s,
    # with room for the estimate to lag a machine that slows down (measured: 0.8 s gave
    # a p99 of 0.94-1.25 s at 3x saturation here, depending on the host's load)
    max_queue_wait_s: float = Field(
        default=0.6, gt=0.0, description="shed (429) when the queued work ahead is longer"
    )
    chunk_ms: float = Field(
        default=2.0, gt=0.0, description="compute per sampler call of a large request"
    )
    # above a 64-agent scene's ~30 ms even on a loaded machine: scenes stay whole (first
    # come, first served), the long ones (100+ steps, hundreds of samples) go in pieces
    chunk_above_ms: float = Field(
        default=200.0, ge=0.0, description="requests estimated above this run in pieces"
    )
    # a lone small request on an idle server is computed on the event loop: the hand-off to
    # the compute thread and back is two thread wake-ups, a few tenths of a ms on an idle VM
    inline_max_ms: float = Field(
        default=1.5,
        ge=0.0,
        le=5.0,
        description="a lone batch estimated at most this, with the compute thread idle, runs "
        "on the event loop (native sampler only; 0: never)",
    )
    torch_threads: int = Field(default=1, ge=1, description="intra-op threads of the model")
    event_loop: Literal["auto", "uvloop", "asyncio"] = Field(
        default="auto", description="auto: uvloop where installed, else asyncio's"
    )
    http_parser: Literal["auto", "httptools", "h11"] = Field(
        default="auto", description="auto: httptools where installed, else h11"
    )
    sampler: Literal["auto", "fused", "torch"] = Field(
        default="auto",
        description="auto: the native fused sampler where built, else PyTorch; fused: "
        "require it; torch: the PyTorch reference",
    )
    # The compute thread gives the GIL up inside the native sampler and needs it back
    # between calls; Python's default interval (5 ms) lets the busy event loop keep it
    # that long each time. Measured at saturation (wrk, 48 connections, one target each):
    # 5 ms 1,421 req/s, 1 ms 1,518, 0.2 ms 1,892-2,061, 0.1 ms 2,067, 0.05 ms 2,148.
    switch_interval_ms: float = Field(
        default=0.1, gt=0.0, le=100.0, description="GIL switch interval of the process"
    )
    drain_seconds: float = Field(default=10.0, ge=0.0, description="grace period on SIGTERM")
    api_keys: str = Field(
        default="", description="comma-separated API keys; with any, predict and models need one"
    )
    api_keys_file: str = Field(default="", description="file of API keys, one per line")
    auth_metrics: bool = Field(default=False, description="/metrics needs a key too")
    docs: bool = Field(default=True, description="serve /docs and /openapi.json")
    ui: bool = Field(
        default=True,
        description="serve the web page /ui (no API key; its calls send the key typed in it) "
        "and its scenes /ui/samples.json (ETH-UCY test frames from CDDM_DATA_ROOT, else "
        "synthetic)",
    )
    tls_cert_file: str = Field(
        default="", description="PEM certificate (chain): HTTPS and gRPC TLS"
    )
    tls_key_file: str = Field(default="", description="PEM private key of tls_cert_file")
    grpc_reflection: bool = Field(default=True, description="gRPC server reflection")

    @model_validator(mode="after")
    def _tls_pair(self) -> Settings:
        if bool(self.tls_cert_file) != bool(self.tls_key_file):
            raise ValueError("CDDM_TLS_CERT_FILE and CDDM_TLS_KEY_FILE go together")
        for name in ("tls_cert_file", "tls_key_file"):
            path = getattr(self, name)
            if path and not Path(path).is_file():
                raise ValueError(f"CDDM_{name.upper()} {path} is not a file")
        return self

"""Inference service: answers ``policy/request`` with ``chunk/policy``.

Stateless by design: each request carries its observations and future-action condition, so the
service can be restarted, moved to a GPU host or replicated. Requests arrive on a latest-only
subscription: when inference is slower than the request rate, older requests are superseded
(counted) instead of queueing. The network runs in a worker thread so telemetry keeps flowing.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import time
from pathlib import Path
from typing import Sequence

from pydantic import BaseModel, ConfigDict, Field

from common.messages import PolicyChunk, PolicyRequest
from common.service import Service, ServiceContext, run_service, service_argparser
from common.transport import StampOrder

log = logging.getLogger("lago.inference")
ROOT = Path(__file__).resolve().parents[2]


def noise_seed(episode: int, obs_step: int) -> int:
    """The diffusion noise seed of a request: the same for the same observation step of the same
    episode in every run and every variant. *Why:* seeded by the request id, a counter over the
    whole run, one episode that took one request more shifted the noise of every later episode,
    so two runs (or two variants) on the same seeds diverged from their first differing episode
    on and could not be compared episode by episode."""
    return (int(episode) * 1_000_003 + int(obs_step)) % (1 << 63)


class InferenceParams(BaseModel):
    model_config = ConfigDict(extra="forbid")

    checkpoint: str = str(ROOT / "checkpoints" / "pick_place_la_cfg")
    device: str = "auto"
    #: CFG guidance scale w (1 = conditional pass only)
    guidance: float = Field(1.0, ge=0.0, le=10.0)
    #: extra latency added before answering, for experiments
    inject_latency_ms: float = Field(0.0, ge=0.0)
    #: seed each request's noise from its episode and observation step (:func:`noise_seed`)
    seeded: bool = True
    num_steps: int | None = Field(None, ge=1, le=100)
    threads: int = Field(2, ge=1)


def checkpoint_path(p: InferenceParams) -> Path:
    """The checkpoint the service loads: a relative path that does not exist from the working
    directory is taken relative to the repository (as stack files write it)."""
    ck = Path(p.checkpoint)
    if not ck.is_absolute() and not ck.exists() and (ROOT / ck).exists():
        ck = ROOT / ck
    return ck


class InferenceService(Service):
    """Diffusion policy inference (LA-CFG + goal head)."""

    name = "inference"

    def __init__(self, config, params=None):
        super().__init__(config, params)
        args = self.params.pop("_args", None)
        for flag, key in (
            ("checkpoint", "checkpoint"),
            ("device", "device"),
            ("guidance", "guidance"),
            ("inject_latency_ms", "inject_latency_ms"),
        ):
            v = getattr(args, flag, None) if args is not None else None
            if v is not None:
                self.params[key] = v
        self.p = InferenceParams(**self.params)
        import torch

        from services.inference.policy import Policy

        torch.set_num_threads(self.p.threads)
        ck = checkpoint_path(self.p)
        self.p = self.p.model_copy(update={"checkpoint": str(ck)})
        if not ck.exists():
            raise FileNotFoundError(f"checkpoint {self.p.checkpoint} does not exist (train one with `lago train`)")
        self.policy = Policy.load(self.p.checkpoint, device=self.p.device)
        log.info(
            "loaded %s (%s, %.1f M params) on %s",
            self.policy.model_id,
            self.policy.variant,
            self.policy.params / 1e6,
            self.policy.device,
        )

    def _images(self, req: PolicyRequest) -> dict | None:
        """The request's frames of the policy's own cameras (a robot may send more); None for a
        low-dim policy. A camera the policy needs and the request lacks fails in ``predict``."""
        cams = self.policy.cfg.cameras
        if not cams:
            return None
        return {c: req.images[c] for c in cams if c in req.images}

    def answer(self, req: PolicyRequest) -> PolicyChunk:
        """Run the policy for one request (raises ValueError on shapes the checkpoint cannot take)."""
        t0 = time.perf_counter()
        actions, goal = self.policy.predict(
            req.obs,
            req.future_actions,
            w=self.p.guidance,
            seed=noise_seed(req.episode, req.obs_step) if self.p.seeded else None,
            images=self._images(req),
            num_steps=self.p.num_steps,
        )
        ms = (time.perf_counter() - t0) * 1e3
        return PolicyChunk(
            request_id=req.request_id,
            episode=req.episode,
            obs_step=req.obs_step,
            actions=actions,
            goal=goal,
            variant=self.policy.variant,
            model_id=self.policy.model_id[:128],
            inference_ms=ms,
            effect_step=req.effect_step,
            effect_pva=req.effect_pva,
            budget_ms=req.budget_ms,
        )

    async def run(self, ctx: ServiceContext) -> None:
        # a replayed or reordered request must not displace the newest one (latest-only slot)
        requests = ctx.transport.subscribe_async(PolicyRequest, accept=StampOrder())
        pub = ctx.transport.publisher(PolicyChunk, block=True)  # a lost chunk costs a whole request cycle
        ctx.gauges["params_m"] = self.policy.params / 1e6
        ctx.gauges["queue_len"] = 0.0
        while not ctx.stopping.is_set():
            req = await requests.get(timeout=0.5)
            ctx.gauges["queue_len"] = float(len(requests))
            if req is None:
                continue
            try:
                chunk = await asyncio.to_thread(self.answer, req)
            except ValueError as exc:
                ctx.counters.inc("rejected_requests")
                log.warning("rejected request %d (obs step %d): %s", req.request_id, req.obs_step, exc)
                continue
            if self.p.inject_latency_ms > 0:
                await asyncio.sleep(self.p.inject_latency_ms / 1e3)
            ctx.latency.add("inference", chunk.inference_ms)
            pub.put(chunk)
            ctx.counters.inc("chunks")


def main(argv: Sequence[str] | None = None) -> int:
    p: argparse.ArgumentParser = service_argparser("inference", InferenceService.__doc__ or "")
    p.add_argument("--checkpoint", help="checkpoint directory (overrides services.inference.params.checkpoint)")
    p.add_argument("--device", help="auto (default: CUDA when present), cpu, cuda, cuda:1")
    p.add_argument("--guidance", type=float, help="CFG guidance scale w")
    p.add_argument("--inject-latency-ms", dest="inject_latency_ms", type=float, help="add latency for experiments")
    return run_service(InferenceService, argv, parser=p)

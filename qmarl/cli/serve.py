"""``qmarl serve``: serve a trained run's actor over HTTP (FastAPI + uvicorn, extra ``serve``)."""

from __future__ import annotations

import argparse
from pathlib import Path

from qmarl.errors import QmarlError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("serve", help="serve a trained policy over HTTP to the AMRs")
    p.add_argument("run_dir", help="a run directory written by qmarl train")
    p.add_argument("--host", default="127.0.0.1", help="bind address (default loopback only)")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument(
        "--token-file", default=None, help="require 'Authorization: Bearer <token>' from this file"
    )
    p.add_argument(
        "--max-batch", type=int, default=1024, help="largest batch of observations per forward"
    )
    p.add_argument("--max-wait-ms", type=float, default=2.0, help="longest wait to fill a batch")
    p.set_defaults(run=run)


def read_token(path: str | None) -> str | None:
    if path is None:
        return None
    p = Path(path)
    if not p.is_file():
        raise QmarlError(f"{path}: token file not found")
    token = p.read_text().strip()
    if not token or any(c.isspace() for c in token):
        raise QmarlError(f"{path}: the token must be one non-empty word")
    return token


def build_app(
    run_dir: str,
    device: str = "cpu",
    token: str | None = None,
    max_batch: int = 1024,
    max_wait_ms: float = 2.0,
):
    from qmarl import __version__
    from qmarl.cli.common import env_factory
    from qmarl.evaluate import load_policy
    from qmarl.nets import count_parameters
    from qmarl.runlog import checkpoint_updates, load_checkpoint
    from qmarl.serve import create_app

    cfg, actor = load_policy(run_dir, device=device)
    env = env_factory(cfg)()
    agent0 = env.possible_agents[0]
    space = env.observation_space(agent0)
    names = [w.name for w in env.scenario.warehouses]

    def decode(a: int) -> dict:
        i, qty, q = env.decode_action(a)
        return {"warehouse": names[i], "quantity_kg": qty, "quality_control": bool(q)}

    state = load_checkpoint(Path(run_dir) / "checkpoint.pt")
    meta = {
        "version": __version__,
        "run_id": f"{Path(run_dir).resolve().name}@update{checkpoint_updates(state)}",
        "scheme": cfg.scheme,
        "scenario": cfg.scenario,
        "agents": list(env.possible_agents),
        "observation_dim": int(space.shape[0]),
        "observation_low": float(space.low.min()),
        "observation_high": float(space.high.max()),
        "actions": int(env.action_space(agent0).n),
        "parameters": count_parameters(actor),
        "circuit": actor.vqc.summary() if hasattr(actor, "vqc") else None,
    }
    return create_app(
        actor, meta, decode, list(env.possible_agents), token, device, max_batch, max_wait_ms
    )


def run(args: argparse.Namespace) -> int:
    try:
        import uvicorn
    except ImportError:
        raise QmarlError(
            "qmarl serve needs FastAPI and uvicorn: pip install 'qmarl-factory[serve]'"
        ) from None
    if not 0 < args.port < 65536:
        raise QmarlError(f"--port must be in 1..65535, got {args.port}")
    app = build_app(
        args.run_dir, args.device, read_token(args.token_file), args.max_batch, args.max_wait_ms
    )
    print(
        f"serving {args.run_dir} on http://{args.host}:{args.port} (POST /act, /act_batch; GET /policy, /health)",
        flush=True,
    )
    uvicorn.run(app, host=args.host, port=args.port, log_level="warning", limit_concurrency=2048)
    return 0

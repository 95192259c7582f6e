"""Decentralised execution over the network: an HTTP policy server with micro-batching.

AMRs send their observations; the server answers each robot's action. Concurrent requests are
gathered for at most ``max_wait_ms`` (or until ``max_batch`` observations) and evaluated as one
batched forward of the actor (:mod:`~qmarl.serve.batcher`), so many robots asking at once cost
one circuit forward. Every bad request gets a 4xx with a one-line ``detail``; nothing leaks a
traceback.

* :mod:`~qmarl.serve.app`: the FastAPI app (routes, token guard, checks, errors);
* :mod:`~qmarl.serve.fastpath`: the plain ASGI app in front of it, which reads every body
  itself (bounded) and answers well-formed ``/act`` and ``/act_batch`` without FastAPI's stack;
* :mod:`~qmarl.serve.server`: the HTTP/1.1 server that runs it, where the network's limits
  (:mod:`~qmarl.serve.limits`) hold: connections per client, TLS, a bounded shutdown; and
  :mod:`~qmarl.serve.connection`, each connection's: header timeout, body bytes as they
  arrive, one request at a time;
* :mod:`~qmarl.serve.schemas`: the request bodies (the OpenAPI schema, docs/openapi.json);
* :mod:`~qmarl.serve.client`: :class:`PolicyClient`, the robots' side (standard library only).

Several server processes can share one port and their counters (:func:`shared_stats`,
``qmarl serve --processes``). docs/distributed.md has the measurements. The names below load
their module when first used, so ``qmarl --help`` imports neither torch nor FastAPI.
"""

from importlib import import_module

_HOME = {
    "create_app": "app",
    "FastPath": "fastpath",
    "Limits": "limits",
    "MicroBatcher": "batcher",
    "PolicyClient": "client",
    "serve": "server",
    "shared_stats": "batcher",
}
__all__ = sorted(_HOME)


def __getattr__(name: str):
    if name not in _HOME:
        raise AttributeError(f"module 'qmarl.serve' has no attribute {name!r}")
    return getattr(import_module(f"qmarl.serve.{_HOME[name]}"), name)

"""``pishgu-edge serve``: the Ray Serve deployment of `pishgu_edge.serve` on this machine, until Ctrl-C.

Starts a local Ray instance of its own (``--address`` joins a running cluster instead), deploys
``--replicas`` replicas of ``--model`` behind ``http://HOST:PORT`` (``POST /predict``, ``POST /streams``,
``GET /healthz``, ``GET /model``) and waits. Needs the ``serve`` extra; Ray is imported only when the
command runs. On a cluster, deploy serve_config.yaml with ``serve deploy`` instead.

Exposure: HTTP listens on 127.0.0.1 unless ``--host`` says otherwise (``--host 0.0.0.0``: every interface;
then set an API token and put a TLS reverse proxy in front, docs/serving.md). The local Ray instance
listens on loopback only and runs with Ray's token authentication (a fresh random token per run unless
RAY_AUTH_MODE / RAY_AUTH_TOKEN are set). ``--api-token-file`` (or PISHGU_API_TOKEN) makes the HTTP API
require ``Authorization: Bearer <token>``.
"""
import argparse
import os
import secrets
import sys
import time
from typing import MutableMapping

from ..errors import PishguError
from ..serve_proxy import PROXY_CALLBACK, PROXY_CALLBACK_ENV
from .args import add_threads, positive_float, positive_int

#: Ray passes a call's arguments and results up to this size inside the call itself, larger ones through its
#: shared-memory object store (default 100 kB). A camera shard's answers to one gateway request are a few hundred
#: kB: through the store they cost the raylet 0.11 of the two cores in the 1,000-camera load (benchmarks/README.md).
INLINE_BYTES_ENV, INLINE_BYTES = "RAY_max_direct_call_object_size", str(2**20)


def non_negative_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}") from None
    if not 0 <= value < 10_000:
        raise argparse.ArgumentTypeError(f"expected a number in [0, 10000), got {text!r}")
    return value


def port_number(text: str) -> int:
    value = positive_int(text)
    if value > 65535:
        raise argparse.ArgumentTypeError(f"expected a port number 1-65535, got {value}")
    return value


def local_ray_environment(env: MutableMapping[str, str]) -> None:
    """Settings of a Ray instance that only this machine may reach, set in `env` before Ray is imported:
    token authentication on (with a fresh token unless one is given), every Ray server on loopback (Ray takes
    the node address 127.0.0.1 only when it believes it runs single-node, which this variable asks for), no
    usage reports, `pishgu_edge.serve_proxy`'s middlewares in Ray's HTTP proxy, and results up to 1 MiB passed
    inside Ray's calls (INLINE_BYTES_ENV)."""
    env.setdefault("RAY_AUTH_MODE", "token")
    if env["RAY_AUTH_MODE"] == "token" and not env.get("RAY_AUTH_TOKEN") and not env.get("RAY_AUTH_TOKEN_PATH"):
        env["RAY_AUTH_TOKEN"] = secrets.token_hex(32)
    env.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    env.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    env.setdefault(PROXY_CALLBACK_ENV, PROXY_CALLBACK)  # per-client limit and JSON errors in Ray's proxy
    env.setdefault(INLINE_BYTES_ENV, INLINE_BYTES)


def add_cli(subparsers) -> argparse.ArgumentParser:
    """Register ``serve`` on an argparse subparsers object."""
    p = subparsers.add_parser("serve", help="serve a model over HTTP with Ray Serve (the serve extra), until Ctrl-C",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", default="eth", help="bundled model name, domain or .onnx path (default eth)")
    p.add_argument("--replicas", type=positive_int, default=1, metavar="N", help="replicas, one Predictor each")
    p.add_argument("--port", type=port_number, default=8000, metavar="P", help="HTTP port (default 8000)")
    p.add_argument("--host", default="127.0.0.1",
                   help="HTTP address (default 127.0.0.1: this machine only; 0.0.0.0: all interfaces, then use "
                        "--api-token-file and a TLS reverse proxy, docs/serving.md)")
    p.add_argument("--api-token-file", metavar="PATH",
                   help="file holding the bearer token the HTTP API requires (default: the PISHGU_API_TOKEN "
                        "variable; neither: no token)")
    p.add_argument("--request-timeout", type=positive_float, default=30.0, metavar="S",
                   help="the proxy's end-to-end limit per request, seconds (default 30; bodies slower than 5 s "
                        "get 408 first)")
    p.add_argument("--max-batch-size", type=positive_int, default=32, metavar="B",
                   help="requests merged into one predict_frames call (default 32; 1: batching off)")
    p.add_argument("--batch-wait-ms", type=non_negative_float, default=5.0, metavar="W",
                   help="longest wait for a batch to fill after its first request (default 5 ms)")
    p.add_argument("--address", default="local",
                   help="Ray cluster to join (default: start a local Ray instance of its own)")
    add_threads(p)
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    local = args.address == "local"
    if local:
        local_ray_environment(os.environ)  # before Ray is imported: it reads them once
    from .. import serve as deployment  # PishguError (exit 2) if Ray Serve is not installed

    token = None
    if args.api_token_file:
        try:
            with open(args.api_token_file, encoding="utf-8") as f:
                token = f.read().strip()
        except OSError as e:
            raise PishguError(f"cannot read --api-token-file: {e}") from None
    app = deployment.build(args.model, replicas=args.replicas, max_batch_size=args.max_batch_size,
                           batch_wait_ms=args.batch_wait_ms, threads=args.threads, api_token=token)
    import ray
    from ray import serve

    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # no reports to Ray's usage statistics server
    # Locally: as many Ray CPUs as cores, or as replicas (one CPU each) if more were asked for.
    ray.init(address=args.address, num_cpus=max(os.cpu_count() or 1, args.replicas) if local else None,
             include_dashboard=False, log_to_driver=False)
    try:
        serve.start(http_options={"host": args.host, "port": args.port, "request_timeout_s": args.request_timeout})
        serve.run(app, name="pishgu", route_prefix="/")
        url = f"http://{args.host}:{args.port}"
        print(f"pishgu-edge serve: model {args.model!r}, {args.replicas} replica(s), batches of up to "
              f"{args.max_batch_size} ({args.batch_wait_ms:g} ms wait) at {url}/predict "
              f"({url}/healthz, {url}/model); Ctrl-C stops", flush=True)
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        print("pishgu-edge serve: stopping", file=sys.stderr, flush=True)
    finally:
        serve.shutdown()
        ray.shutdown()
    return 0

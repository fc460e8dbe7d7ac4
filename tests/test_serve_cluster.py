"""Issue 19, item 4: a real two-node Ray cluster on this machine, deployed with ``serve deploy``.

`ray start --head` and a second `ray start --address ...` (each in its own session, its own custom resource,
2 CPUs, Ray's token authentication, every Ray server on 127.0.0.1), `serve deploy` of a test-sized copy of
serve_config.yaml (2 replicas, one per node; 4 camera-stream shard actors, spread over both nodes), 24 cameras
over ``POST /streams`` through both replicas; then the worker node is killed (SIGKILL to all its processes at
once) while the cameras keep sending, and later a new node joins. Checked:

- the service keeps answering: a request answered 503 (JSON with Retry-After, also for a request that was on the
  dying replica: `pishgu_edge.serve_proxy` in Ray's proxy rewrites Ray's own plain-text 500), and a camera
  answered 503, are sent again; every camera answers again within a bound;
- no answer is ever wrong: each equals a local `TrackStream` fed the same detections (1e-5). An update whose
  answer was lost and that the retry finds already applied ("not after the previous update") is fed to the
  local stream too;
- the cameras whose state was lost (their shard actor ran on the killed node, or was owned by a replica that
  did) answer ``new_stream: true`` exactly once after the kill, where their local reference restarts; every
  other camera never does;
- Serve places the second replica on the node that joins; the restarted shards live on the head.

Nothing here imports Ray in the pytest process: the cluster, the CLIs and the drivers that read the actor table
are subprocesses. Everything is bounded in time; the figures are printed (``pytest -s``).
"""
import http.client
import importlib.util
import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from pishgu_edge.serve_streams import shard_of  # no Ray import: ShardRouter imports it when built

ROOT = Path(__file__).resolve().parents[1]
MODEL = "eth"
SHARDS = 4
GATEWAYS, CAMERAS_PER_GATEWAY, PEDESTRIANS = 4, 6, 4  # 24 cameras
STEP_S = 0.4  # the cameras' own clock: 2.5 Hz, ETH's rate
REQUEST_TIMEOUT = 45.0  # > a shard's 10 s retry window plus a restart; the proxy's own limit is 30 s
START_TIMEOUT = 90.0  # each of: a node up, the application RUNNING
FAILOVER_BOUND_S = 90.0  # every camera answered again, and its lost state announced, within this after the kill
AFTER_RECOVERY = 8  # answers every camera must give after its last failure / announcement
PACE_S = 0.05  # a gateway's pause between requests (the load stays steady on a 2-core machine)


def _cli(name):
    beside = Path(sys.executable).with_name(name)
    return str(beside) if beside.exists() else shutil.which(name)


def _ray_serve_installed():
    spec = importlib.util.find_spec("ray")  # finds ray without importing it
    return spec is not None and any((Path(p) / "serve").is_dir() for p in spec.submodule_search_locations or ())


RAY, SERVE = _cli("ray"), _cli("serve")
pytestmark = pytest.mark.skipif(not (_ray_serve_installed() and RAY and SERVE),
                                reason="ray[serve] and its `ray` / `serve` CLIs are not installed "
                                       "(pip install -e '.[serve]')")

# Ray's CLI refuses to join a node to a cluster while RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0, the setting that keeps
# every Ray server on loopback (with it on, Ray replaces 127.0.0.1 by the machine's address and binds 0.0.0.0).
# This runs Ray's own `ray start` with only that guard lifted, so the worker node too stays on 127.0.0.1 (two
# nodes on one address, as in Ray's own test clusters, ray.cluster_utils).
_JOIN = """import sys, types
import ray._private.ray_constants as constants
import ray.scripts.scripts as scripts
guard = types.ModuleType(constants.__name__)
guard.__dict__.update(constants.__dict__)
guard.ENABLE_RAY_CLUSTER = True  # the CLI's guard only; the address resolution still sees loopback-only mode
scripts.ray_constants = guard
sys.argv = ["ray", *sys.argv[1:]]
sys.exit(scripts.main())
"""

# Where each actor runs and which process owns it (an actor dies with its owner): the GCS actor table. With
# "kill-shards": first ends the camera-shard actors (no restart), so that the next request creates them anew.
_SNAPSHOT = """import json, sys, ray
ray.init(address=sys.argv[1], log_to_driver=False, configure_logging=False)
from ray._private import state
if sys.argv[2:] == ["kill-shards"]:
    for named in ray.util.list_named_actors(all_namespaces=True):
        if named["name"].startswith("pishgu-streams:"):
            ray.kill(ray.get_actor(named["name"], namespace=named["namespace"]), no_restart=True)
nodes = {n["NodeID"]: {"alive": n["Alive"], "resources": n["Resources"]} for n in ray.nodes()}
actors = [{"class": a["ActorClassName"], "name": a["Name"], "node": a["Address"]["NodeID"],
           "owner_node": a["OwnerAddress"]["NodeID"], "port": a["Address"]["Port"],
           "owner_port": a["OwnerAddress"]["Port"]}
          for a in state.actors().values() if a["State"] == "ALIVE"]
print("SNAPSHOT " + json.dumps({"nodes": nodes, "actors": actors}), flush=True)
ray.shutdown()
"""


def _die_with_parent():
    """In the child, before exec: SIGTERM when the test process dies (a killed pytest leaves no cluster behind;
    `ray start --block` stops its node on SIGTERM)."""
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG (Linux)
    except (OSError, AttributeError):
        pass


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def detections(camera: int, k: int):
    """Camera `camera`'s detections at step k: PEDESTRIANS walking at 1-1.6 m/s, 2 cm of noise."""
    rng = np.random.default_rng([7, camera])
    start, angle, speed = rng.uniform(-20, 20, (PEDESTRIANS, 2)), rng.uniform(0, 2 * np.pi, PEDESTRIANS), \
        rng.uniform(1.0, 1.6, PEDESTRIANS)
    velocity = np.stack([np.cos(angle), np.sin(angle)], -1) * speed[:, None]
    xy = start + velocity * (k * STEP_S) + np.random.default_rng([7, camera, k]).normal(0, 0.02, start.shape)
    return {f"p{p}": xy[p].tolist() for p in range(PEDESTRIANS)}


def post(port, body, timeout=REQUEST_TIMEOUT):
    """(status, decoded answer or the raw text, content type) of one POST /streams."""
    connection = http.client.HTTPConnection("127.0.0.1", port, timeout=timeout)
    try:
        connection.request("POST", "/streams", json.dumps(body).encode(), {"Content-Type": "application/json"})
        response = connection.getresponse()
        raw, kind = response.read(), response.getheader("content-type", "")
        try:
            return response.status, json.loads(raw), kind
        except ValueError:  # never expected (every answer is JSON); kept as text for the failure's report
            return response.status, raw[:200].decode("utf-8", "replace"), kind
    finally:
        connection.close()


def difference(answer, result):
    """Why a camera's answer is not the local stream's result (None: equal to 1e-5)."""
    if "error" in answer:
        return f"error {answer}"
    ids = [str(i) for i in result.ids]
    if sorted(answer["predictions"]) != sorted(ids):
        return f"tracks {sorted(answer['predictions'])} != {sorted(ids)}"
    if abs(answer["time"] - result.time) > 1e-9 or not np.allclose(answer["times"], result.times, rtol=0, atol=1e-9):
        return f"time {answer['time']} != {result.time}"
    for track_id, future in answer["predictions"].items():
        if not np.allclose(np.asarray(future), result[track_id], rtol=0, atol=1e-5):
            return f"track {track_id}: max difference {np.abs(np.asarray(future) - result[track_id]).max():.3g}"
    coasting = sorted(i for i, c in zip(ids, result.coasting.tolist()) if c)
    if sorted(answer["coasting"]) != coasting or sorted(answer["restarted"]) != sorted(map(str, result.restarted)):
        return f"coasting/restarted {answer['coasting']}/{answer['restarted']} != {coasting}/{list(result.restarted)}"
    return None


class Gateway(threading.Thread):
    """One camera gateway: its cameras' updates, one request per step, each answer checked against a local
    `TrackStream` per camera. A request that fails as a whole (non-200, no answer) is sent again; a camera
    answered 503 is sent again. An update whose answer was lost may have been applied: if the retry is refused
    as "not after the previous update", it was, and the local stream takes it too (never compared)."""

    def __init__(self, port, predictor, cameras):
        super().__init__(daemon=True)
        self.port, self.predictor, self.cameras = port, predictor, cameras
        self.local = {c: predictor.stream(max_tracks=256) for c in cameras}
        self.step = 0
        self.stop = threading.Event()
        self.problems = []  # wrong answers and unexpected errors: must stay empty
        self.announced = {c: [] for c in cameras}  # the steps at which a camera answered new_stream (after step 0)
        self.last_trouble = {c: None for c in cameras}  # (wall time, step) of the last 503 / retry / announcement
        self.ok_after = {c: 0 for c in cameras}  # answers since then
        self.counts = {"requests": 0, "ok": 0, "http_503": 0, "http_other": 0, "no_answer": 0, "camera_503": 0,
                       "applied_unseen": 0, "compared": 0, "predictions": 0}
        self.statuses = []  # (wall time, status, JSON?, text) of every request that did not answer 200

    def note_trouble(self, camera):
        self.last_trouble[camera], self.ok_after[camera] = (time.monotonic(), self.step), 0

    def run(self):
        try:
            while not self.stop.is_set():
                self.send_step()
                self.step += 1
                time.sleep(PACE_S)
        except Exception as e:  # noqa: BLE001 - reported by the test
            self.problems.append(f"gateway crashed: {e!r}")

    def send_step(self):
        k, t = self.step, 100.0 + self.step * STEP_S
        pending = {c: detections(int(c.split("-")[1]), k) for c in self.cameras}
        uncertain = set()  # sent, but the answer was lost: maybe applied
        deadline = time.monotonic() + FAILOVER_BOUND_S + 30
        while pending:
            if time.monotonic() > deadline:
                self.problems.append(f"step {k}: cameras {sorted(pending)} unanswered for {FAILOVER_BOUND_S + 30:g} s")
                self.stop.set()
                return
            body = {"cameras": {c: {"time": t, "detections": d} for c, d in pending.items()}}
            self.counts["requests"] += 1
            try:
                status, answer, kind = post(self.port, body)
            except OSError as e:  # refused, reset, timed out: the request may or may not have run
                status, answer, kind = 0, repr(e), ""
            if status != 200 or not isinstance(answer, dict) or "cameras" not in answer:
                self.statuses.append((time.monotonic(), status, "json" in kind, str(answer)[:120]))
                self.counts["http_503" if status == 503 else "no_answer" if status == 0 else "http_other"] += 1
                uncertain |= set(pending)
                for c in pending:
                    self.note_trouble(c)
                time.sleep(0.25)
                continue
            self.counts["ok"] += 1
            for camera, reply in answer["cameras"].items():
                if camera not in pending:
                    self.problems.append(f"step {k}: an answer for {camera}, which was not asked")
                    continue
                if "error" in reply:
                    if reply.get("status") == 503:
                        self.counts["camera_503"] += 1
                        uncertain.add(camera)
                        self.note_trouble(camera)
                        continue
                    if camera in uncertain and reply.get("status") == 400 and "not after" in reply["error"]:
                        self.local[camera].update(t, pending.pop(camera))  # the lost answer's update was applied
                        self.counts["applied_unseen"] += 1
                        continue
                    self.problems.append(f"step {k} {camera}: unexpected error {reply}")
                    pending.pop(camera)
                    continue
                if reply.get("new_stream") is not (k == 0):
                    if k == 0 or not reply.get("new_stream"):
                        self.problems.append(f"step {k} {camera}: new_stream {reply.get('new_stream')!r}")
                    else:  # lost state, announced: the reference starts anew from this update too
                        self.announced[camera].append(k)
                        self.local[camera] = self.predictor.stream(max_tracks=256)
                        self.note_trouble(camera)
                result = self.local[camera].update(t, pending.pop(camera))
                why = difference(reply, result)
                if why:
                    self.problems.append(f"step {k} {camera}: {why}")
                self.counts["compared"] += 1
                self.counts["predictions"] += len(reply.get("predictions", {}))
                self.ok_after[camera] += 1


def alive(pid):
    """A process that exists and is not a zombie."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def answered_by(cluster, replica):
    """How many HTTP requests a replica answered: the lines of its Serve access log (``... -- POST / 200 ...``;
    both nodes write their logs under the one temp dir)."""
    replica_id = replica["name"].rsplit("#", 1)[1]
    count = 0
    for path in {p.resolve() for p in Path(cluster.temp).glob(f"session_*/logs/serve/replica_*_{replica_id}.log")}:
        with open(path, errors="replace") as f:
            count += sum(" POST /" in line for line in f)
    return count


class Cluster:
    """Head and worker node as `ray start --block` subprocesses in sessions of their own."""

    def __init__(self):
        self.temp = tempfile.mkdtemp(prefix="pc", dir="/tmp")  # short: Ray's Unix socket paths live under it
        self.token = secrets.token_hex(32)
        self.gcs, self.dashboard, self.http = free_port(), free_port(), free_port()
        env = {k: v for k, v in os.environ.items()
               if not k.startswith("RAY_") and k not in ("PISHGU_API_TOKEN",)}
        env.update(RAY_AUTH_MODE="token", RAY_AUTH_TOKEN=self.token, RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER="0",
                   RAY_USAGE_STATS_ENABLED="0", PYTHONUNBUFFERED="1",
                   # as docs/serving.md asks of every node: our middlewares in Ray's HTTP proxy
                   RAY_SERVE_HTTP_PROXY_CALLBACK_IMPORT_PATH="pishgu_edge.serve_proxy:proxy_middlewares",
                   RAY_max_direct_call_object_size="1048576")
        self.env = env
        self.nodes = {}
        self.logs = {}
        self.ports = 20000 + secrets.randbelow(40) * 250  # workers' ports: below the ephemeral range, 200 per node

    def start_node(self, role):
        base = self.ports + (0 if role == "head" else 200)
        common = ["--block", "--node-ip-address", "127.0.0.1", "--num-cpus", "2", "--num-gpus", "0",
                  "--resources", json.dumps({f"{role}_node": 1}), "--temp-dir", self.temp,
                  "--object-store-memory", str(100 * 2 ** 20), "--disable-usage-stats",
                  "--dashboard-agent-listen-port", str(free_port()),
                  "--min-worker-port", str(base), "--max-worker-port", str(base + 199)]
        if role == "head":
            command = [RAY, "start", "--head", "--port", str(self.gcs), "--dashboard-host", "127.0.0.1",
                       "--dashboard-port", str(self.dashboard), "--include-dashboard", "true",
                       "--ray-client-server-port", str(free_port()), *common]
        else:
            command = [sys.executable, "-c", _JOIN, "start", "--address", f"127.0.0.1:{self.gcs}", *common]
        log = open(os.path.join(self.temp, f"{role}.log"), "wb")
        self.logs[role] = log.name
        self.nodes[role] = subprocess.Popen(command, env=self.env, stdout=log, stderr=subprocess.STDOUT,
                                            stdin=subprocess.DEVNULL, start_new_session=True, cwd=ROOT,
                                            preexec_fn=_die_with_parent)
        log.close()

    def log_tail(self, role, chars=3000):
        try:
            with open(self.logs[role], errors="replace") as f:
                return f.read()[-chars:]
        except (OSError, KeyError):
            return ""

    def wait_started(self, role, seconds=START_TIMEOUT):
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            if "Ray runtime started" in self.log_tail(role, 100_000):
                return
            if self.nodes[role].poll() is not None:
                break
            time.sleep(0.5)
        pytest.fail(f"the {role} node did not start within {seconds:g} s:\n{self.log_tail(role)}")

    def cli(self, *args, timeout=60.0):
        return subprocess.run([SERVE, *args, "--address", f"http://127.0.0.1:{self.dashboard}"], env=self.env,
                              capture_output=True, text=True, timeout=timeout, cwd=ROOT, stdin=subprocess.DEVNULL)

    def snapshot(self, *mode):
        out = subprocess.run([sys.executable, "-c", _SNAPSHOT, f"127.0.0.1:{self.gcs}", *mode], env=self.env,
                             capture_output=True, text=True, timeout=60, cwd=self.temp, stdin=subprocess.DEVNULL)
        line = [x for x in out.stdout.splitlines() if x.startswith("SNAPSHOT ")]
        assert out.returncode == 0 and line, out.stderr[-3000:]
        return json.loads(line[0][len("SNAPSHOT "):])

    def processes_of(self, role):
        """Every process of a node: its session and the descendants of its `ray start` (Ray's workers put
        themselves in process groups of their own)."""
        leader = self.nodes[role].pid
        parents, sessions = {}, {}
        for entry in os.listdir("/proc"):
            if entry.isdigit():
                try:
                    with open(f"/proc/{entry}/stat") as f:
                        fields = f.read().rsplit(")", 1)[1].split()
                    parents[int(entry)], sessions[int(entry)] = int(fields[1]), int(fields[3])
                except (OSError, IndexError, ValueError):
                    pass
        ours = {pid for pid, sid in sessions.items() if sid == leader} | {leader}
        grown = True
        while grown:
            more = {pid for pid, parent in parents.items() if parent in ours} - ours
            ours |= more
            grown = bool(more)
        return ours

    def kill(self, role):
        """The node dies at once: SIGKILL to its process group and to each of its processes. Only while its
        `ray start` is not yet reaped (alive, or a zombie): until then its pid, group and session are ours."""
        if self.nodes[role].returncode is not None:
            return set()
        victims = self.processes_of(role)
        try:
            os.killpg(self.nodes[role].pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        for pid in victims:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        self.nodes[role].wait(30)
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline and any(alive(pid) for pid in victims):
            time.sleep(0.1)
        return victims

    def close(self):
        for role in reversed(list(self.nodes)):
            try:
                self.kill(role)
            except (OSError, subprocess.TimeoutExpired):
                pass
        shutil.rmtree(self.temp, ignore_errors=True)


def deploy_config(cluster, path):
    import yaml

    with open(ROOT / "serve_config.yaml") as f:
        config = yaml.safe_load(f)
    # One proxy, on the head: proxies on both nodes would both bind 127.0.0.1:port on this one machine.
    config["proxy_location"] = "HeadOnly"
    config["http_options"].update(host="127.0.0.1", port=cluster.http)
    app = config["applications"][0]
    assert app["import_path"] == "pishgu_edge.serve:app_builder"
    # The proxy sends a request to its own node's replica when that one has a free slot, else to any: with 2 slots
    # per replica and 4 gateways, the worker's replica takes about half of the requests, and the first request
    # (the one that creates the shard actors, which its replica then owns) goes to the head's.
    app["args"].update(model=MODEL, replicas=2, num_cpus=0.5, threads=1, max_batch_size=2, max_ongoing_requests=2,
                       stream_shards=SHARDS, stream_idle_s=600)  # no camera goes idle during the failover
    # One replica per node (Serve's spreading is best effort): after the kill the second replica waits for a node
    app["deployments"] = [{"name": "pishgu", "max_replicas_per_node": 1}]
    with open(path, "w") as f:
        yaml.safe_dump(config, f)


def wait_running(cluster, seconds):
    deadline, status = time.monotonic() + seconds, ""
    while time.monotonic() < deadline:
        out = cluster.cli("status", timeout=30)
        status = out.stdout + out.stderr
        healthy = False
        try:
            connection = http.client.HTTPConnection("127.0.0.1", cluster.http, timeout=5)
            connection.request("GET", "/healthz")
            healthy = connection.getresponse().status == 200
            connection.close()
        except OSError:
            pass
        if healthy and "status: RUNNING" in status and "DEPLOYING" not in status and "UNHEALTHY" not in status:
            return status
        time.sleep(1.0)
    pytest.fail(f"the application was not RUNNING within {seconds:g} s:\n{status[-3000:]}")


def placement(snapshot):
    """(head node id, worker node id, {shard: actor}, [replica actors]) of a snapshot."""
    roles = {role: [n for n, v in snapshot["nodes"].items() if v["alive"] and f"{role}_node" in v["resources"]]
             for role in ("head", "worker")}
    assert len(roles["head"]) == 1 and len(roles["worker"]) <= 1, snapshot["nodes"]
    shards = {int(a["name"].rsplit(":", 1)[1]): a for a in snapshot["actors"] if a["class"] == "CameraShard"}
    replicas = [a for a in snapshot["actors"] if a["class"].startswith("ServeReplica")]
    return roles["head"][0], (roles["worker"] or [None])[0], shards, replicas


def lost_shards(shards, worker):
    """The shards whose state the loss of the worker node takes: their actor ran there, or their owner did."""
    return {s for s, a in shards.items() if worker in (a["node"], a["owner_node"])}


def seed_shards(cluster, rolls=6):
    """Create the shard actors (one request that touches every shard) until they are spread over both nodes and
    some, but not all, would survive the worker node (kept: on the head and created by the head's replica).
    Ray's SPREAD is best effort (2 of about 25 tries here put all 4 shards on one node); when that happens the
    shards are ended and created again. Returns, per try, each shard's node and its owner's ("h"/"w")."""
    seeds, history = {}, []
    for n in range(1000):
        seeds.setdefault(shard_of(f"seed-{n}", SHARDS), f"seed-{n}")
    for roll in range(1, rolls + 1):
        body = {"cameras": {c: {"time": float(roll), "detections": {}} for c in seeds.values()}}
        status, answer, _ = post(cluster.http, body)
        assert status == 200 and all("error" not in a for a in answer["cameras"].values()), answer
        head, worker, shards, _ = placement(cluster.snapshot())
        assert sorted(shards) == list(range(SHARDS)), shards
        lost = lost_shards(shards, worker)
        spread = {a["node"] for a in shards.values()} == {head, worker}
        history.append("".join("hw"[a["node"] == worker] + "hw"[a["owner_node"] == worker]
                               for _, a in sorted(shards.items())))  # per shard: its node, its owner's node
        if spread and lost and len(lost) < SHARDS:
            return history
        if roll < rolls:
            cluster.snapshot("kill-shards")
    assert spread, f"the shard actors stayed on one node in {rolls} tries: {history}"
    return history  # spread, but the worker's replica created them all: every camera will lose its state


def test_two_node_cluster_survives_the_loss_of_its_worker_node():
    from pishgu_edge import Predictor

    predictor = Predictor(MODEL)
    cluster = Cluster()
    gateways = []
    t0 = time.monotonic()
    try:
        cluster.start_node("head")
        cluster.wait_started("head")
        cluster.start_node("worker")
        cluster.wait_started("worker")
        started = time.monotonic() - t0
        config = os.path.join(cluster.temp, "serve_config.yaml")
        deploy_config(cluster, config)
        out = cluster.cli("deploy", config, timeout=120)
        assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-3000:]
        wait_running(cluster, START_TIMEOUT)
        running = time.monotonic() - t0
        # Ray refuses a driver without the token (test_serve_exposed checks the single-node case the same way)
        env = dict(cluster.env, RAY_AUTH_TOKEN="0" * 64)
        refused = subprocess.run(
            [sys.executable, "-c", f"import ray; ray.init(address='127.0.0.1:{cluster.gcs}', log_to_driver=False)"],
            env=env, capture_output=True, text=True, timeout=60, cwd=cluster.temp, stdin=subprocess.DEVNULL)
        assert refused.returncode != 0 and "token" in refused.stderr.lower(), refused.stderr[-2000:]
        rolls = seed_shards(cluster)

        cameras = [f"cam-{c}" for c in range(GATEWAYS * CAMERAS_PER_GATEWAY)]
        assert {shard_of(c, SHARDS) for c in cameras} == set(range(SHARDS))
        gateways = [Gateway(cluster.http, predictor, cameras[g::GATEWAYS]) for g in range(GATEWAYS)]
        for gateway in gateways:
            gateway.start()

        def wait_steps(steps, seconds=60.0):
            marks = {g: g.step for g in gateways}
            deadline = time.monotonic() + seconds
            while any(g.step < marks[g] + steps for g in gateways) and time.monotonic() < deadline \
                    and not any(g.problems for g in gateways):
                time.sleep(0.2)
            assert all(g.step >= marks[g] + steps for g in gateways), [g.problems for g in gateways]

        wait_steps(10)  # every camera's windows full (from step 7 on)

        # Where everything runs: the shards and the replicas on both nodes
        head, worker, shards, replicas = placement(cluster.snapshot())
        assert {a["node"] for a in shards.values()} == {head, worker}, shards
        assert sorted(a["node"] for a in replicas) == sorted([head, worker]), replicas
        lost_set = lost_shards(shards, worker)
        lost = {c for c in cameras if shard_of(c, SHARDS) in lost_set}
        assert lost, (shards, lost)

        killed_at_step = {g: g.step for g in gateways}
        kill_time = time.monotonic()
        victims = cluster.kill("worker")
        assert len(victims) >= 3 and not any(alive(pid) for pid in victims)  # ray start, raylet, agents, workers

        # Keep sending until every camera has answered AFTER_RECOVERY times since its last trouble, and each
        # lost camera has announced its new stream; bounded
        def recovered():
            return all(g.ok_after[c] >= AFTER_RECOVERY and (c not in lost or g.announced[c])
                       for g in gateways for c in g.cameras)

        deadline = kill_time + FAILOVER_BOUND_S
        while not recovered() and time.monotonic() < deadline and not any(g.problems for g in gateways):
            time.sleep(0.2)
        recovered_at = time.monotonic()
        assert recovered(), ([p for g in gateways for p in g.problems][:20],
                             {c: (g.ok_after[c], g.announced[c]) for g in gateways for c in g.cameras})
        troubles = [g.last_trouble[c][0] for g in gateways for c in g.cameras if g.last_trouble[c] is not None]

        # A node joins again: Serve places the second replica there (one per node), under the same load
        rejoin = time.monotonic()
        cluster.start_node("worker2")
        cluster.wait_started("worker2")
        deadline, replicas_after, shards_after = time.monotonic() + START_TIMEOUT, [], {}
        while time.monotonic() < deadline and len(replicas_after) < 2 and not any(g.problems for g in gateways):
            _, _, shards_after, replicas_after = placement(cluster.snapshot())
            time.sleep(1.0)
        replaced = time.monotonic() - rejoin
        status = wait_running(cluster, START_TIMEOUT)
        wait_steps(5)
        for gateway in gateways:
            gateway.stop.set()
        for gateway in gateways:
            gateway.join(REQUEST_TIMEOUT + 10)
        assert not any(g.is_alive() for g in gateways)

        counts = {key: sum(g.counts[key] for g in gateways) for key in gateways[0].counts}
        joined = [a for a in replicas_after if a["node"] != head]
        served = {"head": answered_by(cluster, next(a for a in replicas if a["node"] == head)),
                  "worker": answered_by(cluster, next(a for a in replicas if a["node"] == worker)),
                  "joined": answered_by(cluster, joined[0]) if joined else 0}
        announced = {c: g.announced[c] for g in gateways for c in g.cameras}
        failures = [(t - kill_time, s, j, x) for g in gateways for t, s, j, x in g.statuses]
        summary = {"nodes_up_s": round(started, 1), "deployed_s": round(running - started, 1), "seed_rolls": rolls,
                   "killed_processes": len(victims),
                   "failover_s": round(max(troubles, default=kill_time) - kill_time, 1),
                   "all_recovered_s": round(recovered_at - kill_time, 1), "replica_back_s": round(replaced, 1),
                   "answered_by_replica": served,
                   "lost_shards": sorted(lost_set), "lost_cameras": len(lost), "cameras": len(cameras),
                   "shard_nodes": {s: "head" if a["node"] == head else "worker" for s, a in sorted(shards.items())},
                   "shard_owners": {s: "head" if a["owner_node"] == head else "worker"
                                    for s, a in sorted(shards.items())},
                   "failed_requests": [(round(t, 1), s, j, x) for t, s, j, x in failures][:20], **counts,
                   "test_s": round(time.monotonic() - t0, 1)}
        print(f"\n[serve cluster] {json.dumps(summary)}")
        problems = [p for g in gateways for p in g.problems]
        assert not problems, problems[:20]
        for camera, steps in announced.items():
            if camera in lost:
                assert len(steps) == 1, (camera, steps)  # exactly once, after the kill
            else:
                assert steps == [], (camera, steps)  # state kept: never a new stream
        for g in gateways:
            assert all(k >= killed_at_step[g] for c in g.cameras for k in g.announced[c])
        # Retried: JSON 503s only (from the deployment, Ray's backpressure, or a request that was on the worker's
        # replica when it died, which Ray answers 500 in plain text and the proxy middleware rewrites); never a
        # JSON 500 of the deployment's own, never a failure before the kill
        assert all(t >= 0 for t, *_ in failures), failures
        assert all(f[1] == 503 and f[2] for f in failures), failures
        assert counts["predictions"] > 0 and counts["compared"] >= len(cameras) * (10 + AFTER_RECOVERY + 5)
        assert served["worker"] > 0 and served["joined"] > 0, served  # the streams ran through both nodes' replicas
        # the lost shards live on the head now; the second replica on the node that joined
        assert len(shards_after) == SHARDS and {a["node"] for a in shards_after.values()} == {head}, shards_after
        assert len(replicas_after) == 2 and "RUNNING: 2" in status, (replicas_after, status)
    finally:
        for gateway in gateways:
            gateway.stop.set()
        cluster.close()

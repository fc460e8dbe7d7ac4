# Ray Serve config for a Ray cluster: `serve deploy serve_config.yaml` (with RAY_ADDRESS or --address
# pointing at the cluster's dashboard, e.g. http://HEAD:8265), or `serve run serve_config.yaml` on one
# machine. On Kubernetes, the same `applications` go under `serveConfigV2` of a KubeRay RayService
# (README, "Many cameras: Ray Serve"). Every node needs pishgu-edge installed: pip install 'pishgu-edge[serve]'
# in the image, or a runtime_env (below, commented out).
# Security (docs/serving.md): start every node with Ray's token authentication (RAY_AUTH_MODE=token and the
# same RAY_AUTH_TOKEN, or RAY_AUTH_TOKEN_PATH, on `ray start` of head and workers); set PISHGU_API_TOKEN on the
# nodes (or runtime_env env_vars from a secret) to require a bearer token; terminate TLS in front of port 8000.
# Also on every node's `ray start`: RAY_SERVE_HTTP_PROXY_CALLBACK_IMPORT_PATH=pishgu_edge.serve_proxy:proxy_middlewares
# (at most PISHGU_MAX_REQUESTS_PER_CLIENT requests in flight per client address, default 32, and JSON for Ray's own
# error answers; behind a reverse proxy set PISHGU_CLIENT_HEADER=X-Forwarded-For), and
# RAY_max_direct_call_object_size=1048576 (camera shards' answers inside Ray's calls, not through its object store).
proxy_location: EveryNode  # one HTTP proxy per node; put a load balancer in front of them
http_options:
  host: 0.0.0.0             # a cluster's proxies must be reachable from the load balancer; firewall the rest
  port: 8000
  request_timeout_s: 30     # end to end, per request (bodies slower than body_timeout_s get 408 first)
applications:
  - name: pishgu
    route_prefix: /
    import_path: pishgu_edge.serve:app_builder
    # runtime_env:
    #   pip: ["pishgu-edge[serve]"]
    args:  # pishgu_edge.serve.build's keywords
      model: eth            # bundled name, domain or .onnx path present on every node
      replicas: 4           # one Predictor each
      max_batch_size: 32    # concurrent requests merged into one predict_frames call; 1 = batching off
      batch_wait_ms: 5      # longest wait for a batch to fill after its first request
      threads: 1            # onnxruntime intra-op threads per replica
      num_cpus: 1           # Ray CPUs reserved per replica
      max_queued_requests: 64   # waiting at each proxy when all replicas are busy; beyond: 503 + Retry-After
      max_body_bytes: 8388608   # larger bodies: 413
      body_timeout_s: 5         # a body slower than this: 408 (slow clients free their slot)
      max_inflight_bytes: 16777216  # request bodies one replica parses at once; beyond: 503 + Retry-After
      stream_shards: 4          # camera-stream shard actors (/streams); each camera lives in exactly one
      stream_max_cameras: 4096  # per shard
      stream_max_tracks: 256    # live tracks per camera
      stream_idle_s: 60         # cameras unseen this long are evicted (their next update says new_stream)
    # Options here override what the builder set, without a redeploy of the code, e.g.:
    # deployments:
    #   - name: pishgu
    #     num_replicas: 8
    #     user_config: {max_batch_size: 64, batch_wait_ms: 2}

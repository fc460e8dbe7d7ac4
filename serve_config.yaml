# Ray Serve config for a Ray cluster: `serve deploy serve_config.yaml` (with RAY_ADDRESS or --address
# pointing at the cluster's dashboard, e.g. http://HEAD:8265), or `serve run serve_config.yaml` on one
# machine. On Kubernetes, the same `applications` go under `serveConfigV2` of a KubeRay RayService
# (README, "Many cameras: Ray Serve"). Every node needs pishgu-edge installed: pip install 'pishgu-edge[serve]'
# in the image, or a runtime_env (below, commented out).
proxy_location: EveryNode  # one HTTP proxy per node; put a load balancer in front of them
http_options:
  host: 0.0.0.0
  port: 8000
  request_timeout_s: 10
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
    # Options here override what the builder set, without a redeploy of the code, e.g.:
    # deployments:
    #   - name: pishgu
    #     num_replicas: 8
    #     user_config: {max_batch_size: 64, batch_wait_ms: 2}

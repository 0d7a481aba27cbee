# The cloud tier as a Ray Serve application, for `serve deploy deploy/ray/serve.yaml` on a running cluster
# (or `serve run deploy/ray/serve.yaml`); deploy/k8s/cloud-rayservice.yaml embeds the same configuration.
# The replicas read their settings (EDGECLOUD_CLOUD_TOKEN first) from the nodes' environment.
proxy_location: EveryNode
http_options:
  host: 0.0.0.0
  port: 8000
applications:
  - name: cloud
    route_prefix: /
    import_path: cloud_server.ray_app:build_app
    args:
      replicas: auto
      min_replicas: "1"
      max_replicas: "4"
      target_ongoing: "4"
      threads: "1"

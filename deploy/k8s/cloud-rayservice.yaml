# The cloud tier as a KubeRay RayService (needs the KubeRay operator): a Ray cluster whose head schedules no
# replica (num-cpus 0) and a worker group that KubeRay's autoscaler grows from 1 to 4 pods as Serve asks
# for replicas (2 per worker pod: one Ray CPU each). serveConfigV2 is deploy/ray/serve.yaml. KubeRay makes
# the service edgecloud-cloud-serve-svc (port 8000) that the edges call.
apiVersion: ray.io/v1
kind: RayService
metadata:
  name: edgecloud-cloud
  labels: {app.kubernetes.io/name: cloud, app.kubernetes.io/part-of: edgecloud}
spec:
  serveConfigV2: |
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
  rayClusterConfig:
    rayVersion: "2.61.0"
    enableInTreeAutoscaling: true
    headGroupSpec:
      rayStartParams:
        num-cpus: "0"
        dashboard-host: 0.0.0.0
      template:
        metadata:
          labels: {app.kubernetes.io/name: cloud, app.kubernetes.io/part-of: edgecloud}
        spec:
          securityContext:
            runAsNonRoot: true
            runAsUser: 10001
            seccompProfile: {type: RuntimeDefault}
          containers:
            - name: ray-head
              image: edgecloud-cloud-ray
              env:
                - name: EDGECLOUD_CLOUD_TOKEN
                  valueFrom: {secretKeyRef: {name: edgecloud-tokens, key: cloud-token}}
                # Serve's HAProxy ingress instead of its Python proxy (README: the proxy capped the cloud)
                - name: RAY_SERVE_ENABLE_HA_PROXY
                  value: "1"
              ports:
                - {name: gcs, containerPort: 6379}
                - {name: dashboard, containerPort: 8265}
                - {name: client, containerPort: 10001}
                - {name: serve, containerPort: 8000}
              resources:
                requests: {cpu: "1", memory: 2Gi}
                limits: {cpu: "1", memory: 2Gi}
              securityContext:
                allowPrivilegeEscalation: false
                capabilities: {drop: [ALL]}
              volumeMounts:
                - {name: ray-tmp, mountPath: /tmp/ray}
          volumes:
            - name: ray-tmp
              emptyDir: {}
    workerGroupSpecs:
      - groupName: cpu
        replicas: 1
        minReplicas: 1
        maxReplicas: 4
        rayStartParams:
          num-cpus: "2"
        template:
          metadata:
            labels: {app.kubernetes.io/name: cloud, app.kubernetes.io/part-of: edgecloud}
          spec:
            securityContext:
              runAsNonRoot: true
              runAsUser: 10001
              seccompProfile: {type: RuntimeDefault}
            containers:
              - name: ray-worker
                image: edgecloud-cloud-ray
                env:
                  - name: EDGECLOUD_CLOUD_TOKEN
                    valueFrom: {secretKeyRef: {name: edgecloud-tokens, key: cloud-token}}
                  - name: RAY_SERVE_ENABLE_HA_PROXY
                    value: "1"
                ports:
                  - {name: serve, containerPort: 8000}
                resources:
                  requests: {cpu: "2", memory: 3Gi}
                  limits: {cpu: "2", memory: 3Gi}
                securityContext:
                  allowPrivilegeEscalation: false
                  capabilities: {drop: [ALL]}
                volumeMounts:
                  - {name: ray-tmp, mountPath: /tmp/ray}
            volumes:
              - name: ray-tmp
                emptyDir: {}

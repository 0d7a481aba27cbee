# The edge of one site (copy the four objects per site, or make a kustomize overlay of each): the int8 fast
# tier and the selector, on a node of the site (beside its cameras), its learned selector table on a
# volume of its own. It calls the cloud's Ray Serve service and serves robots over HTTP and Zenoh (TLS to the
# site's router, as the site's user edge).
apiVersion: v1
kind: ConfigMap
metadata:
  name: edge-site-a-settings
  labels: {app.kubernetes.io/name: edge, app.kubernetes.io/part-of: edgecloud, edgecloud.io/site: site-a}
data:
  EDGECLOUD_EDGE_HOST: "0.0.0.0"
  EDGECLOUD_EDGE_PORT: "8000"
  EDGECLOUD_EDGE_CLOUD_URL: http://edgecloud-cloud-serve-svc:8000
  EDGECLOUD_EDGE_POLICY: selector
  EDGECLOUD_EDGE_ESTIMATOR: empirical
  EDGECLOUD_EDGE_LAM: "0.1"
  EDGECLOUD_EDGE_THREADS: "1"
  EDGECLOUD_EDGE_ONLINE_LEARNING: "true"
  EDGECLOUD_EDGE_STATE_DIR: /var/lib/edgecloud
  EDGECLOUD_EDGE_ZENOH_ENABLED: "true"
  EDGECLOUD_EDGE_ZENOH_MODE: client
  EDGECLOUD_EDGE_ZENOH_CONNECT: '["tls/zenoh-router-site-a:7447"]'
  EDGECLOUD_EDGE_ZENOH_TLS_ROOT_CA: /etc/edgecloud/zenoh/ca.pem
  EDGECLOUD_EDGE_ZENOH_USER: edge
  EDGECLOUD_EDGE_ZENOH_PASSWORD_FILE: /etc/edgecloud/zenoh/zenoh-edge.password
  EDGECLOUD_EDGE_LOG_LEVEL: info
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: edge-site-a-state
  labels: {app.kubernetes.io/name: edge, app.kubernetes.io/part-of: edgecloud, edgecloud.io/site: site-a}
spec:
  accessModes: [ReadWriteOnce]
  resources:
    requests: {storage: 64Mi}
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: edge-site-a
  labels: {app.kubernetes.io/name: edge, app.kubernetes.io/part-of: edgecloud, edgecloud.io/site: site-a}
spec:
  replicas: 1
  strategy: {type: Recreate}  # one writer of the learned table's volume at a time
  selector:
    matchLabels: {app.kubernetes.io/name: edge, edgecloud.io/site: site-a}
  template:
    metadata:
      labels: {app.kubernetes.io/name: edge, app.kubernetes.io/part-of: edgecloud, edgecloud.io/site: site-a}
    spec:
      nodeSelector: {edgecloud.io/site: site-a}
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile: {type: RuntimeDefault}
      containers:
        - name: edge
          image: edgecloud-edge
          command: ["edgecloud-edge"]
          envFrom:
            - configMapRef: {name: edge-site-a-settings}
          env:
            - name: EDGECLOUD_EDGE_CLOUD_TOKEN
              valueFrom: {secretKeyRef: {name: edgecloud-tokens, key: cloud-token}}
            - name: EDGECLOUD_EDGE_ADMIN_TOKEN
              valueFrom: {secretKeyRef: {name: edgecloud-tokens, key: admin-token}}
          ports:
            - {name: http, containerPort: 8000, protocol: TCP}
          startupProbe:  # loading and warming the int8 model
            httpGet: {path: /healthz, port: http}
            periodSeconds: 2
            failureThreshold: 60
          readinessProbe:
            httpGet: {path: /readyz, port: http}
            periodSeconds: 5
            timeoutSeconds: 3
          livenessProbe:
            httpGet: {path: /healthz, port: http}
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          resources:
            requests: {cpu: "2", memory: 1536Mi}
            limits: {cpu: "2", memory: 2Gi}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: [ALL]}
          volumeMounts:
            - {name: state, mountPath: /var/lib/edgecloud}
            - {name: tmp, mountPath: /tmp}
            - {name: zenoh, mountPath: /etc/edgecloud/zenoh, readOnly: true}
      volumes:
        - name: zenoh  # the site's CA and the edge's Zenoh password (make certs)
          secret: {secretName: edge-site-a-zenoh, defaultMode: 0440}
        - name: state
          persistentVolumeClaim: {claimName: edge-site-a-state}
        - name: tmp
          emptyDir: {medium: Memory, sizeLimit: 64Mi}
---
apiVersion: v1
kind: Service
metadata:
  name: edge-site-a
  labels: {app.kubernetes.io/name: edge, app.kubernetes.io/part-of: edgecloud, edgecloud.io/site: site-a}
spec:
  selector: {app.kubernetes.io/name: edge, edgecloud.io/site: site-a}
  ports:
    - {name: http, port: 8000, targetPort: http, protocol: TCP}

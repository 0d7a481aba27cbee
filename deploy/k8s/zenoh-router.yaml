# The site's Zenoh router: robots connect to it from outside the cluster (the LoadBalancer service), the
# site's edge from inside (ClusterIP DNS name zenoh-router-site-a). Routers of other sites link to it with
# their --connect endpoints.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: zenoh-router-site-a
  labels: {app.kubernetes.io/name: zenoh-router, app.kubernetes.io/part-of: edgecloud, edgecloud.io/site: site-a}
spec:
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: zenoh-router, edgecloud.io/site: site-a}
  template:
    metadata:
      labels: {app.kubernetes.io/name: zenoh-router, app.kubernetes.io/part-of: edgecloud, edgecloud.io/site: site-a}
    spec:
      nodeSelector: {edgecloud.io/site: site-a}
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        seccompProfile: {type: RuntimeDefault}
      containers:
        - name: zenohd
          image: eclipse/zenoh:1.10.2
          args: ["--listen", "tcp/0.0.0.0:7447", "--no-multicast-scouting"]
          ports:
            - {name: zenoh, containerPort: 7447, protocol: TCP}
          readinessProbe:
            tcpSocket: {port: zenoh}
            periodSeconds: 5
          livenessProbe:
            tcpSocket: {port: zenoh}
            periodSeconds: 10
            failureThreshold: 3
          resources:
            requests: {cpu: 100m, memory: 64Mi}
            limits: {cpu: "1", memory: 256Mi}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: [ALL]}
---
apiVersion: v1
kind: Service
metadata:
  name: zenoh-router-site-a
  labels: {app.kubernetes.io/name: zenoh-router, app.kubernetes.io/part-of: edgecloud, edgecloud.io/site: site-a}
spec:
  type: LoadBalancer
  selector: {app.kubernetes.io/name: zenoh-router, edgecloud.io/site: site-a}
  ports:
    - {name: zenoh, port: 7447, targetPort: zenoh, protocol: TCP}

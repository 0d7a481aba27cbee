# The site's Zenoh router: robots connect to it from outside the cluster (the LoadBalancer service), the
# site's edge from inside (ClusterIP DNS name zenoh-router-site-a), all over TLS, each as a user of the
# site with its password, under the site's access control (a robot puts only its own frames and reads only
# its own answers). Its certificate, the users' dictionary and the access control are the files of make
# certs, in the Secret zenoh-router-site-a (kustomization.yaml). Routers of other sites link to it with
# their --connect endpoints (as users of its dictionary, granted by edgecloud-zenoh-acl --router).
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
        runAsGroup: 10001
        fsGroup: 10001  # the secret's files are group-readable only
        seccompProfile: {type: RuntimeDefault}
      containers:
        - name: zenohd
          image: eclipse/zenoh:1.10.2
          # zenohd's configuration file holds the access control; TLS and the users' dictionary by --cfg
          args: ["-c", "/etc/zenoh/zenoh-acl.json5", "--listen", "tls/0.0.0.0:7447", "--no-multicast-scouting",
                 "--cfg", 'transport/link/tls/listen_certificate:"/etc/zenoh/router.pem"',
                 "--cfg", 'transport/link/tls/listen_private_key:"/etc/zenoh/router.key"',
                 "--cfg", 'transport/auth/usrpwd/dictionary_file:"/etc/zenoh/zenoh-users.txt"']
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
          volumeMounts:
            - {name: site, mountPath: /etc/zenoh, readOnly: true}
      volumes:
        - name: site
          secret: {secretName: zenoh-router-site-a, defaultMode: 0440}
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

apiVersion: v1
kind: Namespace
metadata:
  name: edgecloud
  labels:
    app.kubernetes.io/part-of: edgecloud
    pod-security.kubernetes.io/enforce: restricted

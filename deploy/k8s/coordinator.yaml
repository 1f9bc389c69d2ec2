# The coordinator: stateless (all state is in PostgreSQL), so it scales behind the Service.
# Tokens and the database URL come from the `la3d` Secret:
#   kubectl create secret generic la3d --from-literal=db=postgres://... \
#     --from-literal=admin-token=... --from-literal=worker-token=...
# Datasets live in a bucket (no shared volume): the data root is its prefix, and the object
# store's endpoint and credentials come from the optional `la3d-object-store` Secret
#   kubectl create secret generic la3d-object-store --from-literal=AWS_REGION=... \
#     --from-literal=AWS_ACCESS_KEY_ID=... --from-literal=AWS_SECRET_ACCESS_KEY=...
# or from the service account's web identity (IRSA, workload identity) instead.
# The models submissions may name come from the `la3d-served-models` ConfigMap
#   kubectl create configmap la3d-served-models --from-file=deploy/k8s/served.toml
# (every stage from la3d's model servers, models.yaml).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: la3d-coordinator
  labels: {app: la3d, component: coordinator}
spec:
  replicas: 2
  selector:
    matchLabels: {app: la3d, component: coordinator}
  template:
    metadata:
      labels: {app: la3d, component: coordinator}
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8081"
        prometheus.io/path: /metrics
    spec:
      containers:
        - name: coordinator
          image: la3d:latest
          # Probes and metrics on a listener of their own (plain HTTP, slots of its own):
          # answered even when clients hold every connection of the API's.
          args: ["serve", "--listen", "0.0.0.0:8080", "--probe-listen", "0.0.0.0:8081",
                 "--data-root", "s3://la3d-datasets", "--log-format", "json",
                 "--models", "served=/etc/la3d/served.toml"]
          envFrom:
            - secretRef: {name: la3d-object-store, optional: true}
          env:
            - name: LA3D_DB
              valueFrom: {secretKeyRef: {name: la3d, key: db}}
            - name: LA3D_ADMIN_TOKEN
              valueFrom: {secretKeyRef: {name: la3d, key: admin-token}}
            - name: LA3D_WORKER_TOKEN
              valueFrom: {secretKeyRef: {name: la3d, key: worker-token}}
            - name: LA3D_LEASE_SECONDS
              value: "30"
          ports:
            - {name: http, containerPort: 8080}
            - {name: probes, containerPort: 8081}
          readinessProbe:
            httpGet: {path: /readyz, port: probes}
          livenessProbe:
            httpGet: {path: /healthz, port: probes}
          resources:
            requests: {cpu: 250m, memory: 64Mi}
            limits: {memory: 256Mi}
          # The models submissions may name (models.yaml's servers; see served.toml).
          volumeMounts:
            - {name: served, mountPath: /etc/la3d, readOnly: true}
      volumes:
        - name: served
          configMap: {name: la3d-served-models}
---
# One coordinator stays up through a node drain.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: la3d-coordinator
spec:
  minAvailable: 1
  selector:
    matchLabels: {app: la3d, component: coordinator}
---
apiVersion: v1
kind: Service
metadata:
  name: la3d-coordinator
  labels: {app: la3d, component: coordinator}
spec:
  selector: {app: la3d, component: coordinator}
  ports:
    - {name: http, port: 8080, targetPort: http}

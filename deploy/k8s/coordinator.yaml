# The coordinator: stateless (all state is in PostgreSQL), so it scales behind the Service.
# Tokens and the database URL come from the `la3d` Secret:
#   kubectl create secret generic la3d --from-literal=db=postgres://... \
#     --from-literal=admin-token=... --from-literal=worker-token=...
# Datasets are read from the `la3d-data` volume claim, mounted at /data everywhere.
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
                 "--data-root", "/data"]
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
          volumeMounts:
            - {name: data, mountPath: /data, readOnly: true}
      volumes:
        - name: data
          persistentVolumeClaim: {claimName: la3d-data}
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

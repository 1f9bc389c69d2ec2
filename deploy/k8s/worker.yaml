# Workers: stateless, any number. The ScaledObject (KEDA) scales them on queue depth, the
# coordinator's la3d_jobs{state="available"} gauge as Prometheus scrapes it.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: la3d-worker
  labels: {app: la3d, component: worker}
spec:
  replicas: 3
  selector:
    matchLabels: {app: la3d, component: worker}
  template:
    metadata:
      labels: {app: la3d, component: worker}
    spec:
      # Longer than the worker's drain (LA3D_GRACE_SECONDS), so SIGTERM lets running jobs
      # finish or hand them back.
      terminationGracePeriodSeconds: 40
      containers:
        - name: worker
          image: la3d:latest
          args: ["work", "--slots", "2", "--kinds", "scene,object", "--log-format", "json",
                 "--models", "served=/etc/la3d/served.toml"]
          # The object store's endpoint and credentials (see coordinator.yaml).
          envFrom:
            - secretRef: {name: la3d-object-store, optional: true}
          env:
            - name: LA3D_COORDINATOR
              value: http://la3d-coordinator:8080
            - name: LA3D_WORKER_TOKEN
              valueFrom: {secretKeyRef: {name: la3d, key: worker-token}}
            - name: LA3D_GRACE_SECONDS
              value: "30"
            # What the worker fetched from the bucket, within the volume's limit.
            - name: LA3D_OBJECT_CACHE_DIR
              value: /cache
            - name: LA3D_OBJECT_CACHE_MIB
              value: "4096"
          resources:
            requests: {cpu: "2", memory: 2Gi, ephemeral-storage: 5Gi}
            limits: {memory: 8Gi, ephemeral-storage: 6Gi}
          volumeMounts:
            - {name: cache, mountPath: /cache}
            # The models the coordinator offers as `served` (see coordinator.yaml).
            - {name: served, mountPath: /etc/la3d, readOnly: true}
      volumes:
        - name: cache
          emptyDir: {sizeLimit: 5Gi}
        - name: served
          configMap: {name: la3d-served-models}
---
# A drain takes at most a quarter of the workers at once; each hands its jobs back.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: la3d-worker
spec:
  maxUnavailable: 25%
  selector:
    matchLabels: {app: la3d, component: worker}
---
apiVersion: keda.sh/v1alpha1
kind: ScaledObject
metadata:
  name: la3d-worker
spec:
  scaleTargetRef:
    name: la3d-worker
  minReplicaCount: 1
  maxReplicaCount: 50
  triggers:
    - type: prometheus
      metadata:
        serverAddress: http://prometheus-server.monitoring:80
        # Jobs waiting per worker replica: 2 slots each, a few jobs of look-ahead.
        query: sum(la3d_jobs{state="available"})
        threshold: "8"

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
      # Longer than the worker's drain, so SIGTERM lets running jobs finish or hand them back.
      terminationGracePeriodSeconds: 40
      containers:
        - name: worker
          image: la3d:latest
          args: ["work", "--slots", "2", "--kinds", "scene,object"]
          env:
            - name: LA3D_COORDINATOR
              value: http://la3d-coordinator:8080
            - name: LA3D_WORKER_TOKEN
              valueFrom: {secretKeyRef: {name: la3d, key: worker-token}}
            - name: LA3D_GRACE_SECONDS
              value: "30"
          resources:
            requests: {cpu: "2", memory: 2Gi}
            limits: {memory: 8Gi}
          volumeMounts:
            - {name: data, mountPath: /data, readOnly: true}
      volumes:
        - name: data
          persistentVolumeClaim: {claimName: la3d-data}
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

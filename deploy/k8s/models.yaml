# la3d's model servers (deploy/models) as a KServe InferenceService on one GPU: one
# process hosts every capability (its file is deploy/models/compose/servers.toml), over
# the Open Inference Protocol that la3d's `backend = "remote"` speaks. Needs KServe (its
# Standard mode: a Deployment and a Service, no Knative) and the NVIDIA device plugin.
#   kubectl create configmap la3d-model-servers --from-file=deploy/models/compose/servers.toml
#   kubectl apply -f deploy/k8s/models.yaml
# The weights go on the `la3d-weights` volume under the names servers.toml gives (the
# README's "Label your own photos" fetches them); nothing is downloaded in the cluster.
# The coordinator offers the `served` models file below to submissions and the workers run
# it: every stage from http://la3d-models-predictor, the Service KServe makes.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: la3d-weights
  labels: {app: la3d, component: models}
spec:
  accessModes: [ReadWriteOnce]
  resources:
    requests: {storage: 100Gi}
---
apiVersion: serving.kserve.io/v1beta1
kind: InferenceService
metadata:
  name: la3d-models
  labels: {app: la3d, component: models}
  annotations:
    serving.kserve.io/deploymentMode: Standard
spec:
  predictor:
    minReplicas: 1
    maxReplicas: 1
    containers:
      - name: kserve-container
        image: la3d-models:latest
        args: ["--config", "/etc/la3d/servers.toml"]
        ports:
          - {name: http1, containerPort: 8080, protocol: TCP}
        readinessProbe:
          httpGet: {path: /v2/health/ready, port: 8080}
          periodSeconds: 10
          # Loading every model from the volume takes minutes.
          failureThreshold: 60
        livenessProbe:
          httpGet: {path: /v2/health/live, port: 8080}
          initialDelaySeconds: 900
          periodSeconds: 30
        resources:
          requests: {cpu: "4", memory: 32Gi}
          limits: {memory: 48Gi, nvidia.com/gpu: "1"}
        volumeMounts:
          - {name: weights, mountPath: /weights, readOnly: true}
          - {name: servers, mountPath: /etc/la3d, readOnly: true}
    volumes:
      - name: weights
        persistentVolumeClaim: {claimName: la3d-weights, readOnly: true}
      - name: servers
        configMap: {name: la3d-model-servers}

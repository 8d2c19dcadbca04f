# A RayCluster for aec_dist (KubeRay >= 1.5.1): head + CPU workers, Ray token auth on.
#   kubectl apply -f deploy/kuberay/raycluster.yaml
# KubeRay makes a Secret "aec-dist" holding the token (key auth_token) and sets
# RAY_AUTH_MODE/RAY_AUTH_TOKEN in every Ray container.
apiVersion: ray.io/v1
kind: RayCluster
metadata:
  name: aec-dist
spec:
  rayVersion: "2.61.0"
  authOptions:
    mode: token
  headGroupSpec:
    rayStartParams:
      dashboard-host: "0.0.0.0"
      metrics-export-port: "8080"
    template:
      spec:
        containers:
          - name: ray-head
            image: aec-dist:0.1.0
            resources:
              requests: {cpu: "4", memory: 8Gi}
              limits: {cpu: "4", memory: 8Gi}
            ports:
              - {containerPort: 6379, name: gcs-server}
              - {containerPort: 8265, name: dashboard}
              - {containerPort: 10001, name: client}
              - {containerPort: 8080, name: metrics}
              - {containerPort: 50051, name: aec-status}
  workerGroupSpecs:
    - groupName: cpu
      replicas: 2
      minReplicas: 1
      maxReplicas: 8
      rayStartParams:
        metrics-export-port: "8080"
      template:
        spec:
          containers:
            - name: ray-worker
              image: aec-dist:0.1.0
              resources:
                requests: {cpu: "4", memory: 8Gi}
                limits: {cpu: "4", memory: 8Gi}
---
# The gRPC status port of a launch running on the head (python -m aec_dist.status
# --address aec-dist-status:50051 from inside the cluster, or kubectl port-forward).
apiVersion: v1
kind: Service
metadata:
  name: aec-dist-status
spec:
  selector:
    ray.io/cluster: aec-dist
    ray.io/node-type: head
  ports:
    - {name: aec-status, port: 50051, targetPort: 50051}

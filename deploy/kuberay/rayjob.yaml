# A RayJob: a cluster made for one training run, removed when it ends (KubeRay >= 1.5.1).
#   kubectl apply -f deploy/kuberay/runs-pvc.yaml   # once: the volume the runs live on
#   kubectl apply -f deploy/kuberay/rayjob.yaml
#   kubectl logs -f job/aec-dist-train      # the launcher's progress
# The run directory is on the PersistentVolumeClaim "aec-dist-runs", not on the head pod's
# disk (deleted with the pod): checkpoints, logs and TensorBoard outlive the cluster, and
# a new RayJob continues the run with --resume /runs/rayjob. Without a volume, a bucket
# does the same: --storage s3://BUCKET/runs/rayjob (credentials from the pod's service
# account or AWS_* variables), then --resume s3://BUCKET/runs/rayjob.
# The status service binds 0.0.0.0, so it is served over TLS with reads behind the token:
#   kubectl create secret tls aec-dist-status-tls --cert=status.crt --key=status.key   # once
# (clients: python -m aec_dist.status --tls-ca status.crt --token-file <run dir>/grpc_token).
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: aec-dist-train
spec:
  entrypoint: >-
    python -m aec_dist.launch --workers 8 --episodes 10000 --run-dir /runs/rayjob
    --grpc-address 0.0.0.0:50051 --grpc-tls-cert /etc/aec-dist-tls/tls.crt
    --grpc-tls-key /etc/aec-dist-tls/tls.key --grpc-read-token
  shutdownAfterJobFinishes: true
  ttlSecondsAfterFinished: 600
  rayClusterSpec:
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
                requests: {cpu: "2", memory: 8Gi}
                limits: {cpu: "2", memory: 8Gi}
              ports:
                - {containerPort: 6379, name: gcs-server}
                - {containerPort: 8265, name: dashboard}
                - {containerPort: 8080, name: metrics}
                - {containerPort: 50051, name: aec-status}
              volumeMounts:
                - {name: runs, mountPath: /runs}
                - {name: status-tls, mountPath: /etc/aec-dist-tls, readOnly: true}
          volumes:
            - name: runs
              persistentVolumeClaim: {claimName: aec-dist-runs}
            - name: status-tls
              secret: {secretName: aec-dist-status-tls}
    workerGroupSpecs:
      - groupName: cpu
        replicas: 2
        minReplicas: 2
        maxReplicas: 2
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

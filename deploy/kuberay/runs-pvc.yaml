# The volume aec_dist runs live on (mounted at /runs in the head pod by rayjob.yaml):
# the parameter server writes the run directory there, so it outlives every pod.
#   kubectl apply -f deploy/kuberay/runs-pvc.yaml
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: aec-dist-runs
spec:
  accessModes: [ReadWriteOnce]
  resources:
    requests:
      storage: 20Gi

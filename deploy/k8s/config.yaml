# The run's config, shared by every pod (copy deploy/configs/multihost/*.toml in):
#   kubectl create configmap gcrl-config --from-file=deploy/configs/multihost/ --dry-run=client -o yaml
# The claims hold the learner's run directory and the detector's model weights.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: gcrl-runs
spec:
  accessModes: [ReadWriteOnce]
  resources:
    requests: {storage: 50Gi}
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: gcrl-models
spec:
  accessModes: [ReadOnlyMany]
  resources:
    requests: {storage: 5Gi}

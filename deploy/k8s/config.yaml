# What every pod mounts, made from files rather than written here:
#   kubectl create configmap gcrl-config --from-file=deploy/configs/cluster/   # run.toml, router.toml
#   bash deploy/make_secrets.sh secrets && kubectl create secret generic gcrl-secrets --from-file=secrets/
# The Secret holds zenoh_password, zenoh_users, tls_ca.pem, tls_router.pem and tls_router.key;
# each pod mounts only the keys it needs, as files under /etc/gcrl/secrets.
# The claims hold the learner's run directory and the detector's model weights.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: gcrl-runs
  labels: {app: gcrl}
spec:
  accessModes: [ReadWriteOnce]
  resources:
    requests: {storage: 50Gi}
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: gcrl-models
  labels: {app: gcrl}
spec:
  accessModes: [ReadOnlyMany]
  resources:
    requests: {storage: 5Gi}

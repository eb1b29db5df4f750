# Learner and detector in one pod on one GPU node; both reach the router over the cluster
# network. Each container asks for a GPU: with one GPU per node, enable the NVIDIA device
# plugin's time-slicing (or MPS) so both can share it. Checkpoints, metrics, logs: the PVC.
# The image: gcrl built with --build-arg VARIANT=gpu (CUDA torch, the detector extra).
# A configuration error (exit 78) shows once as the init container's failure
# (kubectl logs deploy/gcrl-learner -c config-check); Kubernetes retries a Deployment's pod
# whatever it exits with, backing off up to 5 minutes between tries, so fix the config and
# `kubectl rollout restart deployment gcrl-learner`.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: gcrl-learner
  labels: {app: gcrl, role: learner}
spec:
  replicas: 1                       # exactly one learner per run
  strategy: {type: Recreate}        # never two learners at once: the old one stops first
  selector:
    matchLabels: {app: gcrl, role: learner}
  template:
    metadata:
      labels: {app: gcrl, role: learner}
    spec:
      automountServiceAccountToken: false
      securityContext: {runAsNonRoot: true, runAsUser: 10001, runAsGroup: 10001, fsGroup: 10001}
      initContainers:
        - name: config-check            # gcrl config exits 78 and names the key on a bad config
          image: gcrl:0.1.0-gpu
          imagePullPolicy: IfNotPresent
          args: ["config", "/config/run.toml"]
          securityContext: {allowPrivilegeEscalation: false, capabilities: {drop: [ALL]}}
          volumeMounts:
            - {name: config, mountPath: /config, readOnly: true}
      containers:
        - name: learner
          image: gcrl:0.1.0-gpu
          imagePullPolicy: IfNotPresent
          # A restart continues from the PVC's checkpoint (--resume); one that comes before the
          # first checkpoint starts over, moving the dead learner's metrics aside (--fresh).
          command: ["sh", "-c", "exec gcrl learner /config/run.toml --connect tls/gcrl-router:7447
                    $( [ -e runs/multihost/checkpoints/latest.pt ] && echo --resume || echo --fresh )"]
          workingDir: /work
          securityContext: {allowPrivilegeEscalation: false, capabilities: {drop: [ALL]}}
          volumeMounts:
            - {name: config, mountPath: /config, readOnly: true}
            - {name: secrets, mountPath: /etc/gcrl/secrets, readOnly: true}
            - {name: runs, mountPath: /work/runs}
          resources:
            requests: {cpu: "2", memory: 8Gi}
            limits: {nvidia.com/gpu: 1}
        - name: detector
          image: gcrl:0.1.0-gpu
          imagePullPolicy: IfNotPresent
          args: ["detector", "/config/run.toml", "--connect", "tls/gcrl-router:7447"]
          workingDir: /work
          securityContext: {allowPrivilegeEscalation: false, capabilities: {drop: [ALL]}}
          volumeMounts:
            - {name: config, mountPath: /config, readOnly: true}
            - {name: secrets, mountPath: /etc/gcrl/secrets, readOnly: true}
            - {name: models, mountPath: /models, readOnly: true}
          resources:
            requests: {cpu: "1", memory: 4Gi}
            limits: {nvidia.com/gpu: 1}
      volumes:
        - name: config
          configMap: {name: gcrl-config}
        - name: secrets                 # the client side of gcrl-secrets: the password and the CA
          secret:
            secretName: gcrl-secrets
            items:
              - {key: zenoh_password, path: zenoh_password}
              - {key: tls_ca.pem, path: tls_ca.pem}
        - name: runs
          persistentVolumeClaim: {claimName: gcrl-runs}
        - name: models                  # a local copy of the detector weights; nothing is downloaded
          persistentVolumeClaim: {claimName: gcrl-models}

# The actors: replicas is the actor count. A StatefulSet names its pods gcrl-actor-0,
# gcrl-actor-1, ...; each actor takes its --id from that ordinal (the part after the last
# '-' of its hostname), so ids are distinct and stable across restarts.
#   kubectl scale statefulset gcrl-actor --replicas=16
# When the learner reaches its budget it tells every role to stop and the actors exit 0,
# but a StatefulSet restarts them whatever they exit with: end the run with
#   kubectl scale statefulset gcrl-actor --replicas=0
# Each actor archives to its own volume (rollouts-gcrl-actor-N); deploy/README.md
# ("Gathering the archives") copies them out for gcrl inspect / gcrl export.
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: gcrl-actor
  labels: {app: gcrl, role: actor}
spec:
  serviceName: gcrl-actor
  replicas: 8
  podManagementPolicy: Parallel      # start all actors at once, not one after another
  selector:
    matchLabels: {app: gcrl, role: actor}
  template:
    metadata:
      labels: {app: gcrl, role: actor}
    spec:
      automountServiceAccountToken: false
      securityContext: {runAsNonRoot: true, runAsUser: 10001, runAsGroup: 10001, fsGroup: 10001}
      containers:
        - name: actor
          image: gcrl:0.1.0
          imagePullPolicy: IfNotPresent
          command: ["sh", "-c", "exec gcrl actor /config/run.toml --id \"${HOSTNAME##*-}\"
                    --connect tls/gcrl-router:7447"]
          workingDir: /work
          securityContext: {allowPrivilegeEscalation: false, capabilities: {drop: [ALL]}}
          volumeMounts:
            - {name: config, mountPath: /config, readOnly: true}
            - {name: secrets, mountPath: /etc/gcrl/secrets, readOnly: true}
            - {name: rollouts, mountPath: /work/runs}   # this actor's MCAP archive
          resources:
            requests: {cpu: "1", memory: 2Gi}   # one core per actor scales best (torch uses 1 thread)
      volumes:
        - name: config
          configMap: {name: gcrl-config}
        - name: secrets                 # the client side of gcrl-secrets: the password and the CA
          secret:
            secretName: gcrl-secrets
            items:
              - {key: zenoh_password, path: zenoh_password}
              - {key: tls_ca.pem, path: tls_ca.pem}
  volumeClaimTemplates:                # one archive volume per actor, kept across restarts
    - metadata: {name: rollouts}
      spec:
        accessModes: [ReadWriteOnce]
        resources:
          requests: {storage: 20Gi}
---
apiVersion: v1
kind: Service
metadata:
  name: gcrl-actor
  labels: {app: gcrl, role: actor}
spec:
  clusterIP: None                      # headless: only gives the StatefulSet's pods their names
  selector: {app: gcrl, role: actor}

# The actors: replicas is the actor count. A StatefulSet names its pods gcrl-actor-0,
# gcrl-actor-1, ...; each actor takes its --id from that ordinal (the part after the last
# '-' of its hostname), so ids are distinct and stable across restarts.
#   kubectl scale statefulset gcrl-actor --replicas=16
# When the learner reaches its budget it tells every role to stop and the actors exit 0,
# but a StatefulSet restarts them whatever they exit with: end the run with
#   kubectl scale statefulset gcrl-actor --replicas=0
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
      containers:
        - name: actor
          image: gcrl:latest
          command: ["sh", "-c", "exec gcrl actor /config/run.toml --id \"${HOSTNAME##*-}\"
                    --connect tcp/gcrl-router:7447"]
          workingDir: /work
          env:
            - {name: MUJOCO_GL, value: egl}
          volumeMounts:
            - {name: config, mountPath: /config, readOnly: true}
            - {name: rollouts, mountPath: /work/runs}   # this actor's MCAP archive
          resources:
            requests: {cpu: "1", memory: 2Gi}   # one core per actor scales best (torch uses 1 thread)
      volumes:
        - name: config
          configMap: {name: gcrl-config}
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

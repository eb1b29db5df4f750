# The run's Zenoh router: every other pod connects to the Service gcrl-router:7447.
# Not applied on the machine this project was built on; see deploy/README.md ("Kubernetes").
apiVersion: apps/v1
kind: Deployment
metadata:
  name: gcrl-router
  labels: {app: gcrl, role: router}
spec:
  replicas: 1
  selector:
    matchLabels: {app: gcrl, role: router}
  template:
    metadata:
      labels: {app: gcrl, role: router}
    spec:
      containers:
        - name: router
          image: gcrl:latest
          command: ["gcrl", "router", "/config/router.toml", "--listen", "tcp/0.0.0.0:7447"]
          ports:
            - {containerPort: 7447, name: zenoh}
          volumeMounts:
            - {name: config, mountPath: /config, readOnly: true}
          resources:
            requests: {cpu: "500m", memory: 256Mi}
      volumes:
        - name: config
          configMap: {name: gcrl-config}
---
apiVersion: v1
kind: Service
metadata:
  name: gcrl-router
  labels: {app: gcrl, role: router}
spec:
  selector: {app: gcrl, role: router}
  ports:
    - {name: zenoh, port: 7447, targetPort: zenoh, protocol: TCP}

# The run's Zenoh router (gcrl router, from the small gcrl-router image): every other pod
# connects to the Service, tls/gcrl-router:7447, and presents the password of gcrl-secrets.
# It listens on TLS only, with the certificate deploy/make_secrets.sh made for gcrl-router.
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
      automountServiceAccountToken: false
      securityContext: {runAsNonRoot: true, runAsUser: 10001, runAsGroup: 10001, fsGroup: 10001}
      containers:
        - name: router
          image: gcrl-router:0.1.0
          imagePullPolicy: IfNotPresent
          args: ["router", "/config/router.toml", "--listen", "tls/0.0.0.0:7447"]
          ports:
            - {containerPort: 7447, name: zenoh}
          securityContext: {allowPrivilegeEscalation: false, capabilities: {drop: [ALL]}}
          volumeMounts:
            - {name: config, mountPath: /config, readOnly: true}
            - {name: secrets, mountPath: /etc/gcrl/secrets, readOnly: true}
          resources:
            requests: {cpu: "500m", memory: 256Mi}
      volumes:
        - name: config
          configMap: {name: gcrl-config}
        - name: secrets
          secret:
            secretName: gcrl-secrets
            items:
              - {key: zenoh_users, path: zenoh_users}
              - {key: tls_ca.pem, path: tls_ca.pem}
              - {key: tls_router.pem, path: tls_router.pem}
              - {key: tls_router.key, path: tls_router.key}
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

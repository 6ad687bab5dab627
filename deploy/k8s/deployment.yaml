apiVersion: apps/v1
kind: Deployment
metadata:
  name: cddm
  labels: {app: cddm}
spec:
  replicas: 2
  selector:
    matchLabels: {app: cddm}
  template:
    metadata:
      labels: {app: cddm}
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8000"
        prometheus.io/path: /metrics
    spec:
      # Longer than the preStop pause (5) + CDDM_DRAIN_SECONDS (20) + 1 s of sending: the
      # server drains, then exits by itself before the kubelet's SIGKILL.
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
      containers:
        - name: cddm
          image: cddm:latest
          imagePullPolicy: IfNotPresent
          envFrom:
            - configMapRef: {name: cddm-settings}
          lifecycle:
            # SIGTERM only once the endpoints controller and the proxies have taken the
            # pod out of rotation: clients see no refused connections during rollouts
            preStop:
              exec: {command: ["sleep", "5"]}
          ports:
            - {name: http, containerPort: 8000}
            - {name: grpc, containerPort: 50051}
          readinessProbe:
            httpGet: {path: /readyz, port: http}
            periodSeconds: 2
            failureThreshold: 2
          livenessProbe:
            httpGet: {path: /healthz, port: http}
            initialDelaySeconds: 10
            periodSeconds: 10
          startupProbe:
            httpGet: {path: /healthz, port: http}
            periodSeconds: 2
            failureThreshold: 30
          resources:
            requests: {cpu: "2", memory: 1Gi}
            limits: {cpu: "2", memory: 2Gi}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true

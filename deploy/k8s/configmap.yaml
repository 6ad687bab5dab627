apiVersion: v1
kind: ConfigMap
metadata:
  name: cddm-settings
  labels: {app: cddm}
data:
  CDDM_HOST: "0.0.0.0"
  CDDM_HTTP_PORT: "8000"
  CDDM_GRPC_PORT: "50051"
  CDDM_DEFAULT_MODEL: pedestrian
  CDDM_TORCH_THREADS: "1"
  CDDM_BATCH_WINDOW_MS: "1.0"
  CDDM_MAX_BATCH_AGENTS: "32"
  CDDM_QUEUE_BOUND: "512"
  CDDM_DRAIN_SECONDS: "20"

"""The CDDM prediction service: a protocol-free core with REST and gRPC front ends."""

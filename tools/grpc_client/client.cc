// A compiled gRPC load client for scripts/bench_served.py: the generated C++ stubs,
// one channel, a serialized cddm.v1.PredictRequest read from a file, sent open loop
// at a fixed rate; prints the latencies (ms, from each call's intended send time) as
// JSON. Built on demand by the benchmark where libgrpc++ and protoc are installed
// (Debian: libgrpc++-dev protobuf-compiler-grpc); never part of the service.
//
//   client HOST:PORT REQUEST_FILE RATE SECONDS
#include <grpcpp/grpcpp.h>

#include <chrono>
#include <cstdio>
#include <fstream>
#include <sstream>
#include <string>
#include <thread>
#include <vector>

#include "cddm/v1/predictor.grpc.pb.h"

int main(int argc, char** argv) {
  if (argc != 5) {
    std::fprintf(stderr, "usage: %s HOST:PORT REQUEST_FILE RATE SECONDS\n", argv[0]);
    return 2;
  }
  std::ifstream in(argv[2], std::ios::binary);
  std::stringstream bytes;
  bytes << in.rdbuf();
  cddm::v1::PredictRequest request;
  if (!request.ParseFromString(bytes.str())) {
    std::fprintf(stderr, "cannot parse %s\n", argv[2]);
    return 2;
  }
  const double rate = std::stod(argv[3]), seconds = std::stod(argv[4]);
  auto channel = grpc::CreateChannel(argv[1], grpc::InsecureChannelCredentials());
  auto stub = cddm::v1::TrajectoryPredictor::NewStub(channel);
  using clock = std::chrono::steady_clock;
  auto call = [&]() {
    grpc::ClientContext ctx;
    ctx.set_deadline(std::chrono::system_clock::now() + std::chrono::seconds(30));
    cddm::v1::PredictResponse response;
    return stub->Predict(&ctx, request, &response);
  };
  for (int i = 0; i < 5; i++) call();  // warm: connection, first allocations
  std::vector<double> ms;
  int failed = 0;
  const auto start = clock::now();
  const auto gap = std::chrono::duration<double>(1.0 / rate);
  for (long i = 0;; i++) {
    const auto due = start + std::chrono::duration_cast<clock::duration>(gap * i);
    if (std::chrono::duration<double>(due - start).count() >= seconds) break;
    std::this_thread::sleep_until(due);
    const grpc::Status status = call();
    if (!status.ok()) failed++;
    ms.push_back(std::chrono::duration<double, std::milli>(clock::now() - due).count());
  }
  std::printf("{\"failed\": %d, \"ms\": [", failed);
  for (size_t i = 0; i < ms.size(); i++) std::printf(i ? ", %.4f" : "%.4f", ms[i]);
  std::printf("]}\n");
  return 0;
}

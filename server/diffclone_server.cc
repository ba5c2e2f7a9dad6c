// diffclone_server: serves DiffClone policies over gRPC (docs/api.md).
#include <pthread.h>
#include <signal.h>

#include <cstdio>
#include <iostream>
#include <string>
#include <utility>
#include <vector>

#include "absl/flags/flag.h"
#include "absl/flags/parse.h"
#include "absl/flags/usage.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_split.h"
#include "absl/time/time.h"
#include "common/image_limits.h"
#include "model/preprocess.h"
#include "server/policy_server.h"

ABSL_FLAG(std::vector<std::string>, weights, {},
          "Policy weights file(s) (.bin). Repeat the flag or give a comma-separated list to "
          "serve several models side by side, each named by its file's task; the first is "
          "the default model.");
ABSL_FLAG(std::string, host, "0.0.0.0", "Address to listen on (gRPC and metrics).");
ABSL_FLAG(int, port, 50051, "gRPC port (0: any free port, printed at start).");
ABSL_FLAG(int, metrics_port, 9090,
          "Port of the Prometheus endpoint http://HOST:PORT/metrics (0: any free port; -1: off).");
ABSL_FLAG(std::string, batching, "step",
          "How requests share the model: step (rows join and leave the running batch between "
          "denoising steps, so no request waits for another's whole loop; deadlines can "
          "shorten schedules) or request (a batch of requests with the same settings runs its "
          "whole loop together). The bc_mlp and vinn baselines have no steps and always batch "
          "by request.");
ABSL_FLAG(int, max_batch_size, 16,
          "Samples per batch, across requests (>= 1); with --batching step, rows per U-Net "
          "pass.");
ABSL_FLAG(int, max_queue_delay_us, 2000,
          "How long the oldest queued request may wait for others to share its batch (us; "
          "with --batching step, only when nothing is running). "
          "Long enough for just-answered robots to send their next observation and join, so "
          "batches do not split into groups out of phase; 0: start as soon as the model is "
          "free (lowest latency for a lone client).");
ABSL_FLAG(int, max_queue, 256,
          "Requests waiting per model; beyond this Act answers RESOURCE_EXHAUSTED at once.");
ABSL_FLAG(int, threads, 0, "Compute threads per model (0: one per CPU).");
ABSL_FLAG(std::string, encoder_precision, "auto",
          "The image encoder's arithmetic: f32 (exact parity with PyTorch), bf16 (about twice "
          "as fast; needs avx512_bf16), int8 (files exported with --dtype int8 --calibration; "
          "u8 activations in calibrated ranges), or auto: int8 for int8 encoders on CPUs with "
          "avx512_vnni, bf16 for "
          "files whose encoder weights are stored in bf16 (the speed mode), f32 otherwise.");
ABSL_FLAG(absl::Duration, grace_period, absl::Seconds(10),
          "On SIGTERM/SIGINT: how long calls in flight may take to finish before they are "
          "cancelled.");
ABSL_FLAG(absl::Duration, max_connection_age, absl::InfiniteDuration(),
          "Send clients a GOAWAY on connections older than this (+-10% jitter), e.g. 2m: they "
          "reconnect and resolve the target again, which is how round-robin clients of a "
          "headless Service find new replicas. Calls in flight are not cut (see "
          "--max_connection_age_grace). inf: never.");
ABSL_FLAG(absl::Duration, max_connection_age_grace, absl::InfiniteDuration(),
          "With --max_connection_age: after its GOAWAY, how long the connection's calls and "
          "Control streams may go on before it is closed under them. inf: until they end (a "
          "robot's session is never cut).");
ABSL_FLAG(int, max_message_bytes, 16 << 20,
          "Largest request or response message (bytes). Raw 1080p RGB8 frames need 6.3 MB.");
ABSL_FLAG(int, max_samples, 64, "Largest num_samples per request.");
ABSL_FLAG(int64_t, max_image_pixels, diffclone::kDefaultMaxImagePixels,
          "Largest image accepted (width * height, raw or encoded).");
ABSL_FLAG(int, max_image_width, diffclone::kDefaultMaxImageSide,
          "Widest image accepted, in pixels (raw, or a JPEG/PNG's header, read before decoding).");
ABSL_FLAG(int, max_image_height, diffclone::kDefaultMaxImageSide,
          "Tallest image accepted, in pixels (as --max_image_width).");
ABSL_FLAG(int, max_steps, 0,
          "Most denoising steps (num_inference_steps) per request, a model's default included "
          "when a request sets none; 0: each model's num_train_timesteps.");
ABSL_FLAG(int, max_streams_per_client, 64,
          "Most open Control streams per client: per token name with --auth_tokens, else per "
          "client IP address (clients behind one proxy or NAT share it). Beyond it Control "
          "answers RESOURCE_EXHAUSTED. 0: no limit.");
ABSL_FLAG(std::string, auth_tokens, "",
          "Bearer tokens: a file with one token per line, as TOKEN or NAME TOKEN ('#' starts a "
          "comment line). Every diffclone.v1.Policy call and server reflection then need "
          "\"authorization: Bearer TOKEN\" metadata with one of them (UNAUTHENTICATED "
          "otherwise); health checks stay open. SIGHUP reads the file again. Use it with TLS: "
          "over plaintext the tokens can be read off the network.");
ABSL_FLAG(std::string, tls_cert, "",
          "TLS: the server's certificate chain, PEM (its certificate first, then any "
          "intermediates). Give it with --tls_key: gRPC is then served over TLS only and "
          "plaintext clients are refused. Neither: plaintext. The metrics endpoint stays plain "
          "HTTP.");
ABSL_FLAG(std::string, tls_key, "", "TLS: the private key of --tls_cert, PEM, unencrypted.");
ABSL_FLAG(std::string, tls_client_ca, "",
          "Mutual TLS: CA certificate(s), PEM. Every client must present a certificate signed "
          "by one of them, or the handshake fails. Needs --tls_cert and --tls_key.");

namespace {

int Fail(const std::string& message) {
  std::cerr << "diffclone_server: " << message << "\n";
  return 1;
}

pthread_t g_main_thread;

// Runs only on a thread that does not block the signal (main blocks it): pending on main, it
// reaches main's sigwait. pthread_kill is async-signal-safe.
void ForwardToMain(int signal) { pthread_kill(g_main_thread, signal); }

// absl keeps only the last value of a repeated flag: collect every --weights occurrence.
std::vector<std::string> AllWeights(int argc, char** argv) {
  std::vector<std::string> paths;
  auto add = [&](const std::string& list) {
    for (absl::string_view p : absl::StrSplit(list, ',', absl::SkipEmpty())) {
      paths.emplace_back(p);
    }
  };
  for (int i = 1; i < argc; ++i) {
    const std::string arg = argv[i];
    if (arg == "--") break;
    for (const std::string prefix : {"--weights", "-weights"}) {
      if (arg == prefix && i + 1 < argc) {
        add(argv[++i]);
      } else if (arg.rfind(prefix + "=", 0) == 0) {
        add(arg.substr(prefix.size() + 1));
      }
    }
  }
  return paths;
}

}  // namespace

int main(int argc, char** argv) {
  absl::SetProgramUsageMessage(
      "Serves DiffClone policies over gRPC (service diffclone.v1.Policy, health and "
      "reflection on):\n"
      "  diffclone_server --weights pour.bin [--weights scoop.bin] [--port 50051]\n"
      "      [--tls_cert server.pem --tls_key server.key [--tls_client_ca clients-ca.pem]]\n"
      "      [--auth_tokens tokens.txt]\n"
      "SIGTERM/SIGINT drain the server: health goes NOT_SERVING, calls in flight get "
      "--grace_period to finish, then it exits 0. SIGHUP reads --auth_tokens again.");
  // Before main starts any thread, so every thread it starts inherits the mask and only
  // sigwait below takes the signals.
  sigset_t stop_signals;
  sigemptyset(&stop_signals);
  sigaddset(&stop_signals, SIGTERM);
  sigaddset(&stop_signals, SIGINT);
  sigaddset(&stop_signals, SIGHUP);
  pthread_sigmask(SIG_BLOCK, &stop_signals, nullptr);
  // Threads that libraries start before main (OpenBLAS starts its workers as it is loaded)
  // block none of them, and the kernel may deliver a signal to any thread that does not
  // block it: with the default action, a SIGHUP or SIGTERM arriving while main is not in
  // sigwait would end the process at once. Such a thread hands it to main instead.
  g_main_thread = pthread_self();
  struct sigaction forward = {};
  forward.sa_handler = ForwardToMain;
  forward.sa_flags = SA_RESTART;
  sigemptyset(&forward.sa_mask);
  for (int s : {SIGTERM, SIGINT, SIGHUP}) sigaction(s, &forward, nullptr);

  absl::ParseCommandLine(argc, argv);
  diffclone::server::ServerOptions options;
  options.weights = AllWeights(argc, argv);
  if (options.weights.empty()) return Fail("--weights is required");
  options.host = absl::GetFlag(FLAGS_host);
  options.port = absl::GetFlag(FLAGS_port);
  options.metrics_port = absl::GetFlag(FLAGS_metrics_port);
  options.threads = absl::GetFlag(FLAGS_threads);
  options.max_message_bytes = absl::GetFlag(FLAGS_max_message_bytes);
  if (absl::StatusOr<diffclone::server::BatchingMode> mode =
          diffclone::server::ParseBatchingMode(absl::GetFlag(FLAGS_batching));
      mode.ok()) {
    options.batcher.batching = *mode;
  } else {
    return Fail("--batching must be step or request");
  }
  options.batcher.max_batch_size = absl::GetFlag(FLAGS_max_batch_size);
  options.batcher.max_queue_delay =
      std::chrono::microseconds(absl::GetFlag(FLAGS_max_queue_delay_us));
  options.batcher.max_queue = absl::GetFlag(FLAGS_max_queue);
  options.limits.max_samples = absl::GetFlag(FLAGS_max_samples);
  options.limits.max_image_pixels = absl::GetFlag(FLAGS_max_image_pixels);
  options.limits.max_image_width = absl::GetFlag(FLAGS_max_image_width);
  options.limits.max_image_height = absl::GetFlag(FLAGS_max_image_height);
  options.limits.max_steps = absl::GetFlag(FLAGS_max_steps);
  options.limits.max_streams_per_client = absl::GetFlag(FLAGS_max_streams_per_client);
  options.auth_tokens_file = absl::GetFlag(FLAGS_auth_tokens);
  options.tls.cert_file = absl::GetFlag(FLAGS_tls_cert);
  options.tls.key_file = absl::GetFlag(FLAGS_tls_key);
  options.tls.client_ca_file = absl::GetFlag(FLAGS_tls_client_ca);
  options.max_connection_age = absl::GetFlag(FLAGS_max_connection_age);
  options.max_connection_age_grace = absl::GetFlag(FLAGS_max_connection_age_grace);
  const absl::Duration grace = absl::GetFlag(FLAGS_grace_period);
  if (const std::string p = absl::GetFlag(FLAGS_encoder_precision); p == "f32") {
    options.encoder_precision = diffclone::EncoderPrecision::kF32;
  } else if (p == "bf16") {
    options.encoder_precision = diffclone::EncoderPrecision::kBf16;
  } else if (p == "int8") {
    options.encoder_precision = diffclone::EncoderPrecision::kInt8;
  } else if (p != "auto") {
    return Fail("--encoder_precision must be auto, f32, bf16 or int8");
  }

  if (options.port < 0 || options.port > 65535) return Fail("--port must be in [0, 65535]");
  if (options.metrics_port < -1 || options.metrics_port > 65535) {
    return Fail("--metrics_port must be -1 (off) or in [0, 65535]");
  }
  if (options.batcher.max_batch_size < 1 || options.batcher.max_batch_size > 4096) {
    return Fail("--max_batch_size must be in [1, 4096]");
  }
  if (options.batcher.max_queue_delay.count() < 0) return Fail("--max_queue_delay_us must be >= 0");
  if (options.batcher.max_queue < 1) return Fail("--max_queue must be >= 1");
  if (options.threads < 0) return Fail("--threads must be >= 0");
  if (options.max_message_bytes < 1024) return Fail("--max_message_bytes must be >= 1024");
  if (options.limits.max_samples < 1) return Fail("--max_samples must be >= 1");
  if (options.limits.max_image_pixels < 1) return Fail("--max_image_pixels must be >= 1");
  for (const auto& [flag, value] :
       {std::pair{"--max_image_width", options.limits.max_image_width},
        std::pair{"--max_image_height", options.limits.max_image_height}}) {
    if (value < 1 || value > diffclone::kMaxImageSide) {
      return Fail(absl::StrCat(flag, " must be in [1, ", diffclone::kMaxImageSide, "]"));
    }
  }
  if (options.limits.max_steps < 0) return Fail("--max_steps must be >= 0");
  if (options.limits.max_streams_per_client < 0) {
    return Fail("--max_streams_per_client must be >= 0 (0: no limit)");
  }
  if (grace < absl::ZeroDuration()) return Fail("--grace_period must be >= 0");

  absl::StatusOr<std::unique_ptr<diffclone::server::PolicyServer>> server =
      diffclone::server::PolicyServer::Start(options);
  if (!server.ok()) return Fail(std::string(server.status().message()));
  if (!options.auth_tokens_file.empty() && !options.tls.enabled()) {
    std::cerr << "diffclone_server: warning: --auth_tokens without --tls_cert/--tls_key: the "
                 "bearer tokens cross the network in plaintext, and anyone who can see the "
                 "traffic can reuse them. Serve TLS, or keep the port on a trusted network.\n";
  }
  std::string models;
  for (const auto& m : (*server)->registry().models()) {
    models += (models.empty() ? "" : ", ") + m->name + " (" + m->path + ")";
  }
  std::printf("diffclone_server: serving %s on %s:%d", models.c_str(), options.host.c_str(),
              (*server)->port());
  if (options.tls.enabled()) {
    std::printf(options.tls.client_ca_file.empty() ? " (TLS)" : " (mutual TLS)");
  }
  if (const auto* auth = (*server)->authenticator(); auth != nullptr) {
    std::printf(", %zu bearer token%s", auth->size(), auth->size() == 1 ? "" : "s");
  }
  if ((*server)->metrics_port() >= 0) std::printf(", metrics on :%d", (*server)->metrics_port());
  std::printf("\n");
  std::fflush(stdout);

  int signal = 0;
  while (sigwait(&stop_signals, &signal) == 0 && signal == SIGHUP) {
    if (absl::Status s = (*server)->ReloadAuthTokens(); s.ok()) {
      std::printf("diffclone_server: SIGHUP: %zu bearer tokens from %s\n",
                  (*server)->authenticator()->size(), options.auth_tokens_file.c_str());
      std::fflush(stdout);
    } else {
      std::cerr << "diffclone_server: SIGHUP: " << s.message()
                << (absl::IsFailedPrecondition(s) ? "" : "; the tokens in use stay") << "\n";
    }
  }
  std::printf("diffclone_server: %s: draining (grace period %s)\n",
              signal == SIGTERM ? "SIGTERM" : "SIGINT", absl::FormatDuration(grace).c_str());
  std::fflush(stdout);
  (*server)->Drain(grace);
  std::printf("diffclone_server: stopped\n");
  return 0;
}

// Prometheus metrics for the policy server: counters, gauges and histograms in labelled
// families, rendered in the text exposition format (version 0.0.4) that Prometheus scrapes.
//
// Updating a metric is lock-free (atomics) so the serving path can count every request;
// looking up a labelled child takes the family's mutex, so hot paths look children up once
// and keep the reference (children live as long as the registry and never move).
#ifndef DIFFCLONE_SERVER_METRICS_H_
#define DIFFCLONE_SERVER_METRICS_H_

#include <atomic>
#include <cstdint>
#include <map>
#include <memory>
#include <mutex>
#include <set>
#include <string>
#include <variant>
#include <vector>

namespace diffclone::server {

class Counter {
 public:
  void Increment(double by = 1.0);  // by >= 0
  double value() const { return value_.load(std::memory_order_relaxed); }

 private:
  std::atomic<double> value_{0.0};
};

class Gauge {
 public:
  void Set(double v) { value_.store(v, std::memory_order_relaxed); }
  void Add(double by);
  double value() const { return value_.load(std::memory_order_relaxed); }

 private:
  std::atomic<double> value_{0.0};
};

// Observations counted into fixed upper bounds (cumulative "le" buckets plus +Inf, _sum, _count).
class Histogram {
 public:
  explicit Histogram(std::vector<double> upper_bounds);  // Sorted ascending, finite.
  void Observe(double v);

  const std::vector<double>& upper_bounds() const { return bounds_; }
  // Non-cumulative count of bucket i (i == upper_bounds().size(): above the last bound).
  uint64_t bucket_count(size_t i) const { return counts_[i].load(std::memory_order_relaxed); }
  uint64_t count() const { return count_.load(std::memory_order_relaxed); }
  double sum() const { return sum_.load(std::memory_order_relaxed); }

 private:
  std::vector<double> bounds_;
  std::unique_ptr<std::atomic<uint64_t>[]> counts_;
  std::atomic<uint64_t> count_{0};
  std::atomic<double> sum_{0.0};
};

// Bucket bounds: `count` bounds from `start`, each `factor` times the previous.
std::vector<double> ExponentialBuckets(double start, double factor, int count);

enum class MetricType { kCounter, kGauge, kHistogram };

// One metric name with a fixed list of label names; a child per combination of label values.
template <typename M>
class Family {
 public:
  // The child for these label values (one per label name, in order), made on first use.
  M& WithLabels(const std::vector<std::string>& values);
  // A metric without labels (the family has no label names).
  M& Get() { return WithLabels({}); }

 private:
  friend class MetricsRegistry;
  Family(std::string name, std::string help, std::vector<std::string> label_names,
         std::vector<double> buckets);
  void AppendTo(std::string* out) const;  // HELP, TYPE and one sample group per child.

  std::string name_, help_;
  std::vector<std::string> label_names_;
  std::vector<double> buckets_;  // Histograms only.
  mutable std::mutex mu_;
  std::map<std::vector<std::string>, std::unique_ptr<M>> children_;
};

class MetricsRegistry {
 public:
  // Names must be valid Prometheus names and unique in the registry (a duplicate is a
  // programming error: the process aborts with a message). The family lives as long as the
  // registry.
  Family<Counter>& AddCounter(const std::string& name, const std::string& help,
                              std::vector<std::string> label_names = {});
  Family<Gauge>& AddGauge(const std::string& name, const std::string& help,
                          std::vector<std::string> label_names = {});
  Family<Histogram>& AddHistogram(const std::string& name, const std::string& help,
                                  std::vector<std::string> label_names,
                                  std::vector<double> upper_bounds);

  // Every family in registration order, children sorted by label values: HELP and TYPE lines,
  // label values escaped (backslash, quote, newline), histogram buckets cumulative.
  std::string Render() const;

 private:
  template <typename M>
  Family<M>& Add(const std::string& name, const std::string& help,
                 std::vector<std::string> label_names, std::vector<double> buckets);

  using AnyFamily = std::variant<std::unique_ptr<Family<Counter>>, std::unique_ptr<Family<Gauge>>,
                                 std::unique_ptr<Family<Histogram>>>;

  mutable std::mutex mu_;
  std::vector<AnyFamily> families_;     // Registration order.
  std::set<std::string> sample_names_;  // Every name a family's samples use, for duplicates.
};

}  // namespace diffclone::server

#endif  // DIFFCLONE_SERVER_METRICS_H_

#include "server/metrics.h"

#include <algorithm>
#include <charconv>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <functional>
#include <type_traits>
#include <utility>

#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/string_view.h"

namespace diffclone::server {
namespace {

// Registration mistakes are bugs in the server, not conditions to handle at run time.
[[noreturn]] void Fail(absl::string_view metric, absl::string_view why) {
  std::fprintf(stderr, "metrics: metric \"%.*s\": %.*s\n", static_cast<int>(metric.size()),
               metric.data(), static_cast<int>(why.size()), why.data());
  std::abort();
}

// Relaxed order is enough: a metric publishes no other memory.
void AtomicAdd(std::atomic<double>& a, double by) {
  double old = a.load(std::memory_order_relaxed);
  while (!a.compare_exchange_weak(old, old + by, std::memory_order_relaxed)) {
  }
}

bool IsNameStart(char c, bool colon_ok) {
  return (c >= 'a' && c <= 'z') || (c >= 'A' && c <= 'Z') || c == '_' || (colon_ok && c == ':');
}

bool IsValidName(absl::string_view name, bool colon_ok) {
  if (name.empty() || !IsNameStart(name[0], colon_ok)) return false;
  return std::all_of(name.begin(), name.end(),
                     [&](char c) { return IsNameStart(c, colon_ok) || (c >= '0' && c <= '9'); });
}

bool IsValidMetricName(absl::string_view name) { return IsValidName(name, /*colon_ok=*/true); }

// Names starting with "__" are reserved for Prometheus itself.
bool IsValidLabelName(absl::string_view name) {
  return IsValidName(name, /*colon_ok=*/false) && !absl::StartsWith(name, "__");
}

bool AreValidBounds(const std::vector<double>& bounds) {
  return std::all_of(bounds.begin(), bounds.end(), [](double b) { return std::isfinite(b); }) &&
         std::adjacent_find(bounds.begin(), bounds.end(), std::greater_equal<double>()) ==
             bounds.end();
}

// Integers print without exponent or fraction ("42", "1000000"); anything else prints as the
// shortest text that parses back to the same double.
void AppendNumber(std::string* out, double v) {
  if (std::isnan(v)) {
    out->append("NaN");
  } else if (std::isinf(v)) {
    out->append(v > 0 ? "+Inf" : "-Inf");
  } else if (std::trunc(v) == v && std::fabs(v) < 0x1p53) {
    absl::StrAppend(out, static_cast<int64_t>(v));
  } else {
    char buf[32];
    out->append(buf, std::to_chars(buf, buf + sizeof(buf), v).ptr);
  }
}

void AppendEscaped(std::string* out, absl::string_view s, bool escape_quote) {
  for (char c : s) {
    if (c == '\\') {
      out->append("\\\\");
    } else if (c == '\n') {
      out->append("\\n");
    } else if (c == '"' && escape_quote) {
      out->append("\\\"");
    } else {
      out->push_back(c);
    }
  }
}

// `labels` is the rendered `a="x",b="y"` list of a child, possibly empty.
void AppendSampleStart(std::string* out, absl::string_view name, absl::string_view suffix,
                       absl::string_view labels) {
  absl::StrAppend(out, name, suffix);
  if (!labels.empty()) absl::StrAppend(out, "{", labels, "}");
  out->push_back(' ');
}

void AppendSamples(std::string* out, absl::string_view name, absl::string_view labels,
                   const Counter& c) {
  AppendSampleStart(out, name, "", labels);
  AppendNumber(out, c.value());
  out->push_back('\n');
}

void AppendSamples(std::string* out, absl::string_view name, absl::string_view labels,
                   const Gauge& g) {
  AppendSampleStart(out, name, "", labels);
  AppendNumber(out, g.value());
  out->push_back('\n');
}

void AppendSamples(std::string* out, absl::string_view name, absl::string_view labels,
                   const Histogram& h) {
  const std::string prefix = labels.empty() ? "" : absl::StrCat(labels, ",");
  const std::vector<double>& bounds = h.upper_bounds();
  uint64_t cumulative = 0;
  for (size_t i = 0; i <= bounds.size(); ++i) {
    cumulative += h.bucket_count(i);
    std::string le = prefix + "le=\"";
    if (i < bounds.size()) {
      AppendNumber(&le, bounds[i]);
    } else {
      le.append("+Inf");
    }
    le.push_back('"');
    AppendSampleStart(out, name, "_bucket", le);
    absl::StrAppend(out, cumulative, "\n");
  }
  AppendSampleStart(out, name, "_sum", labels);
  AppendNumber(out, h.sum());
  out->push_back('\n');
  // The bucket total, not count(): an Observe racing this scrape may have reached one and not
  // yet the other, and Prometheus expects _count to equal the +Inf bucket.
  AppendSampleStart(out, name, "_count", labels);
  absl::StrAppend(out, cumulative, "\n");
}

template <typename M>
constexpr const char* kTypeName = std::is_same_v<M, Counter> ? "counter"
                                  : std::is_same_v<M, Gauge> ? "gauge"
                                                             : "histogram";

}  // namespace

void Counter::Increment(double by) {
  // A counter only goes up. Dropping a bad increment keeps a metrics bug from taking the
  // server down.
  if (!(by >= 0)) return;
  AtomicAdd(value_, by);
}

void Gauge::Add(double by) { AtomicAdd(value_, by); }

Histogram::Histogram(std::vector<double> upper_bounds)
    : bounds_(std::move(upper_bounds)),
      counts_(std::make_unique<std::atomic<uint64_t>[]>(bounds_.size() + 1)) {
  if (!AreValidBounds(bounds_)) Fail("(histogram)", "bounds must be finite and ascending");
}

void Histogram::Observe(double v) {
  // NaN is not <= any bound, so it lands in the +Inf bucket (lower_bound would put it first).
  const size_t i = std::isnan(v)
                       ? bounds_.size()
                       : std::lower_bound(bounds_.begin(), bounds_.end(), v) - bounds_.begin();
  counts_[i].fetch_add(1, std::memory_order_relaxed);
  AtomicAdd(sum_, v);
  count_.fetch_add(1, std::memory_order_relaxed);
}

std::vector<double> ExponentialBuckets(double start, double factor, int count) {
  if (!(start > 0) || !(factor > 1) || count < 1) {
    Fail("(ExponentialBuckets)", "needs start > 0, factor > 1 and count >= 1");
  }
  std::vector<double> bounds;
  bounds.reserve(count);
  for (double b = start; static_cast<int>(bounds.size()) < count; b *= factor) {
    bounds.push_back(b);
  }
  return bounds;
}

template <typename M>
Family<M>::Family(std::string name, std::string help, std::vector<std::string> label_names,
                  std::vector<double> buckets)
    : name_(std::move(name)),
      help_(std::move(help)),
      label_names_(std::move(label_names)),
      buckets_(std::move(buckets)) {}

template <typename M>
M& Family<M>::WithLabels(const std::vector<std::string>& values) {
  if (values.size() != label_names_.size()) {
    Fail(name_, absl::StrCat(values.size(), " label values given, ", label_names_.size(),
                             " label names declared"));
  }
  std::lock_guard<std::mutex> lock(mu_);
  std::unique_ptr<M>& child = children_[values];
  if (child == nullptr) {
    if constexpr (std::is_same_v<M, Histogram>) {
      child = std::make_unique<Histogram>(buckets_);
    } else {
      child = std::make_unique<M>();
    }
  }
  return *child;
}

template <typename M>
void Family<M>::AppendTo(std::string* out) const {
  absl::StrAppend(out, "# HELP ", name_, " ");
  AppendEscaped(out, help_, /*escape_quote=*/false);
  absl::StrAppend(out, "\n# TYPE ", name_, " ", kTypeName<M>, "\n");
  std::lock_guard<std::mutex> lock(mu_);
  std::string labels;
  for (const auto& [values, child] : children_) {
    labels.clear();
    for (size_t i = 0; i < values.size(); ++i) {
      absl::StrAppend(&labels, i == 0 ? "" : ",", label_names_[i], "=\"");
      AppendEscaped(&labels, values[i], /*escape_quote=*/true);
      labels.push_back('"');
    }
    AppendSamples(out, name_, labels, *child);
  }
}

template class Family<Counter>;
template class Family<Gauge>;
template class Family<Histogram>;

template <typename M>
Family<M>& MetricsRegistry::Add(const std::string& name, const std::string& help,
                                std::vector<std::string> label_names, std::vector<double> buckets) {
  if (!IsValidMetricName(name)) Fail(name, "invalid metric name");
  for (size_t i = 0; i < label_names.size(); ++i) {
    const std::string& label = label_names[i];
    if (!IsValidLabelName(label)) Fail(name, absl::StrCat("invalid label name \"", label, "\""));
    if (std::is_same_v<M, Histogram> && label == "le") {
      Fail(name, "a histogram cannot have a label named \"le\"");
    }
    if (std::find(label_names.begin(), label_names.begin() + i, label) != label_names.begin() + i) {
      Fail(name, absl::StrCat("label name \"", label, "\" given twice"));
    }
  }
  if (std::is_same_v<M, Histogram> && !AreValidBounds(buckets)) {
    Fail(name, "histogram bounds must be finite and ascending");
  }

  // A histogram's samples use three names besides its own; a counter called "x_count" next to
  // a histogram "x" would make the exposition ambiguous.
  std::vector<std::string> names = {name};
  if (std::is_same_v<M, Histogram>) {
    for (const char* suffix : {"_bucket", "_sum", "_count"}) names.push_back(name + suffix);
  }
  std::lock_guard<std::mutex> lock(mu_);
  for (const std::string& n : names) {
    if (sample_names_.contains(n)) Fail(name, absl::StrCat("name \"", n, "\" already registered"));
  }
  sample_names_.insert(names.begin(), names.end());
  // Family's constructor is private to this class, so make_unique cannot reach it.
  auto* family = new Family<M>(name, help, std::move(label_names), std::move(buckets));
  families_.emplace_back(std::unique_ptr<Family<M>>(family));
  return *family;
}

Family<Counter>& MetricsRegistry::AddCounter(const std::string& name, const std::string& help,
                                             std::vector<std::string> label_names) {
  return Add<Counter>(name, help, std::move(label_names), {});
}

Family<Gauge>& MetricsRegistry::AddGauge(const std::string& name, const std::string& help,
                                         std::vector<std::string> label_names) {
  return Add<Gauge>(name, help, std::move(label_names), {});
}

Family<Histogram>& MetricsRegistry::AddHistogram(const std::string& name, const std::string& help,
                                                 std::vector<std::string> label_names,
                                                 std::vector<double> upper_bounds) {
  return Add<Histogram>(name, help, std::move(label_names), std::move(upper_bounds));
}

std::string MetricsRegistry::Render() const {
  std::string out;
  std::lock_guard<std::mutex> lock(mu_);
  for (const AnyFamily& family : families_) {
    std::visit([&out](const auto& f) { f->AppendTo(&out); }, family);
  }
  return out;
}

}  // namespace diffclone::server

#include "ivpost/inference/certificate.h"

#include <torch/serialize.h>
#include <yaml-cpp/yaml.h>

#include <algorithm>
#include <cmath>
#include <filesystem>
#include <stdexcept>
#include <string>
#include <utility>
#include <vector>

#include "ivpost/io/verified_archive.h"
#include "ivpost/util/shape_string.h"

namespace ivpost::inference {
namespace {

constexpr const char* kFormatTag = "ivpost-certificate";

std::string MetadataYaml(const Certificate& c) {
  YAML::Emitter out;
  out << YAML::BeginMap;
  out << YAML::Key << "parameters" << YAML::Value << YAML::BeginSeq;
  for (int64_t i = 0; i < c.space.dim(); ++i) {
    out << YAML::Flow << YAML::BeginMap << YAML::Key << "name" << YAML::Value << c.space.names()[i]
        << YAML::Key << "low" << YAML::Value << c.space.low()[i] << YAML::Key << "high"
        << YAML::Value << c.space.high()[i] << YAML::EndMap;
  }
  out << YAML::EndSeq;
  out << YAML::Key << "condition" << YAML::Value << YAML::Flow << c.condition;
  out << YAML::Key << "context_names" << YAML::Value << YAML::Flow << c.context_names;
  out << YAML::Key << "flow" << YAML::Value << YAML::BeginMap;
  if (c.nsf) {
    // A MAF's metadata names no type (every file before NSF is a MAF), so that
    // MAF certificates stay byte-identical to the ones older ivpost writes.
    const auto& f = c.nsf_options;
    out << YAML::Key << "type" << YAML::Value << "nsf";
    out << YAML::Key << "features" << YAML::Value << f.features();
    out << YAML::Key << "context_features" << YAML::Value << f.context_features();
    out << YAML::Key << "hidden" << YAML::Value << f.hidden();
    out << YAML::Key << "transforms" << YAML::Value << f.transforms();
    out << YAML::Key << "bins" << YAML::Value << f.bins();
    out << YAML::Key << "tail_bound" << YAML::Value << f.tail_bound();
    out << YAML::Key << "blocks" << YAML::Value << f.blocks();
    out << YAML::Key << "context_layers" << YAML::Value << f.context_layers();
    out << YAML::Key << "lu_linear" << YAML::Value << f.lu_linear();
    out << YAML::Key << "seed" << YAML::Value << f.seed();
    out << YAML::Key << "support" << YAML::Value << (f.bounded() ? "box" : "unbounded");
  } else if (c.mdn) {
    const auto& f = c.mdn_options;
    out << YAML::Key << "type" << YAML::Value << "mdn";
    out << YAML::Key << "features" << YAML::Value << f.features();
    out << YAML::Key << "context_features" << YAML::Value << f.context_features();
    out << YAML::Key << "hidden" << YAML::Value << f.hidden();
    out << YAML::Key << "components" << YAML::Value << f.components();
    out << YAML::Key << "seed" << YAML::Value << f.seed();
    out << YAML::Key << "support" << YAML::Value << (f.bounded() ? "box" : "unbounded");
  } else {
    const auto& f = c.flow_options;
    out << YAML::Key << "features" << YAML::Value << f.features();
    out << YAML::Key << "context_features" << YAML::Value << f.context_features();
    out << YAML::Key << "hidden" << YAML::Value << f.hidden();
    out << YAML::Key << "transforms" << YAML::Value << f.transforms();
    out << YAML::Key << "blocks" << YAML::Value << f.blocks();
    out << YAML::Key << "batch_norm" << YAML::Value << f.batch_norm();
    out << YAML::Key << "seed" << YAML::Value << f.seed();
    // Box support is always the parameters' box (CheckSupport), so a word says it.
    out << YAML::Key << "support" << YAML::Value << (f.bounded() ? "box" : "unbounded");
  }
  out << YAML::EndMap;
  const auto& s = c.sampling;
  out << YAML::Key << "sampling" << YAML::Value << YAML::BeginMap;
  out << YAML::Key << "max_batch" << YAML::Value << s.max_batch;
  out << YAML::Key << "warn_acceptance" << YAML::Value << s.warn_acceptance;
  out << YAML::Key << "max_proposals" << YAML::Value << s.max_proposals;
  out << YAML::Key << "max_seconds" << YAML::Value << s.max_seconds;
  out << YAML::EndMap;
  const auto& p = c.provenance;
  out << YAML::Key << "provenance" << YAML::Value << YAML::BeginMap;
  out << YAML::Key << "name" << YAML::Value << p.name;
  out << YAML::Key << "spec_hash" << YAML::Value << p.spec_hash;
  out << YAML::Key << "seed" << YAML::Value << p.seed;
  out << YAML::Key << "rounds" << YAML::Value << p.rounds;
  out << YAML::Key << "simulations" << YAML::Value << p.simulations;
  out << YAML::Key << "simulator" << YAML::Value << p.simulator;
  out << YAML::Key << "created" << YAML::Value << p.created;
  out << YAML::Key << "ivpost_version" << YAML::Value << p.ivpost_version;
  out << YAML::EndMap;
  out << YAML::Key << "calibration" << YAML::Value << YAML::BeginMap;
  out << YAML::Key << "prior_success_rate" << YAML::Value << c.calibration.prior_success_rate;
  out << YAML::Key << "prior_simulations" << YAML::Value << c.calibration.prior_simulations;
  out << YAML::EndMap;
  out << YAML::EndMap;
  return out.c_str();
}

template <typename T>
T Get(const YAML::Node& node, const char* key, const std::string& path) {
  const YAML::Node v = node[key];
  if (!v)
    throw std::runtime_error(path + ": certificate metadata lacks '" + std::string(key) + "'");
  try {
    return v.as<T>();
  } catch (const YAML::Exception&) {
    throw std::runtime_error(path + ": certificate metadata '" + std::string(key) +
                             "' has the wrong type");
  }
}

// A flow with box support must live on exactly the certificate's parameter
// box: the metadata records only "box", and the loader rebuilds the bounds
// from the parameters.
template <typename Options>
void CheckSupport(const Certificate& c, const Options& f, const Options& recorded) {
  if (f.bounded() != recorded.bounded()) {
    throw std::invalid_argument(
        "SaveCertificate: flow_options and the flow disagree on box support");
  }
  if (f.bounded() && (f.support_low() != c.space.low() || f.support_high() != c.space.high())) {
    throw std::invalid_argument(
        "SaveCertificate: the flow's box support is not the certificate's parameter box");
  }
}

void CheckSupport(const Certificate& c) {
  if (c.nsf) {
    CheckSupport(c, c.nsf->options(), c.nsf_options);
  } else if (c.mdn) {
    CheckSupport(c, c.mdn->options(), c.mdn_options);
  } else {
    CheckSupport(c, c.flow->options(), c.flow_options);
  }
}

// NaN or inf anywhere in the numbers that define q would make sampling spin
// (no draw is ever inside the box) and log_prob NaN: refused at load.
void RequireFiniteContents(const Certificate& c, const std::string& path) {
  auto finite = [](const std::vector<double>& v) {
    return std::all_of(v.begin(), v.end(), [](double x) { return std::isfinite(x); });
  };
  if (!finite(c.space.low()) || !finite(c.space.high())) {
    throw std::runtime_error(path + ": corrupt: non-finite values in the parameter box");
  }
  if (!finite(c.condition)) {
    throw std::runtime_error(path + ": corrupt: non-finite values in r* (condition)");
  }
  const flows::Flow flow = c.estimator();
  for (const auto& p : flow->named_parameters()) {
    io::RequireFinite(p.value(), path, "flow parameter", p.key());
  }
  for (const auto& b : flow->named_buffers()) {
    io::RequireFinite(b.value(), path, "flow buffer", b.key());
  }
}

// The bounds the spec puts on NSF's options (experiment/spec.cc), checked
// before the module is built so that a corrupt file gets one line, not a
// multi-line c10::Error from a zero-width Linear.
void CheckNsfOptions(const flows::NsfOptions& o, const std::string& path) {
  if (o.hidden() < 1 || o.transforms() < 1 || o.blocks() < 0 || o.bins() < 1 ||
      o.context_layers() < 0 || !(o.tail_bound() > 0) || !std::isfinite(o.tail_bound())) {
    throw std::runtime_error(
        path + ": certificate metadata flow (nsf) has hidden " + std::to_string(o.hidden()) +
        ", transforms " + std::to_string(o.transforms()) + ", blocks " +
        std::to_string(o.blocks()) + ", bins " + std::to_string(o.bins()) + ", context_layers " +
        std::to_string(o.context_layers()) + ", tail_bound " + std::to_string(o.tail_bound()) +
        "; expected hidden, transforms, bins >= 1, blocks, context_layers >= 0, tail_bound > 0");
  }
}

// The spec's bounds on MDN's options (experiment/spec.cc), checked before the
// module is built, as CheckNsfOptions.
void CheckMdnOptions(const flows::MdnOptions& o, const std::string& path) {
  if (o.hidden() < 1 || o.components() < 1) {
    throw std::runtime_error(path + ": certificate metadata flow (mdn) has hidden " +
                             std::to_string(o.hidden()) + ", components " +
                             std::to_string(o.components()) +
                             "; expected hidden >= 1, components >= 1");
  }
}

}  // namespace

flows::Flow Certificate::estimator() const {
  if (nsf) return flows::Flow(nsf);
  if (mdn) return flows::Flow(mdn);
  return flows::Flow(flow);
}

flows::FlowOptions Certificate::estimator_options() const {
  if (nsf) return flows::FlowOptions(nsf_options);
  if (mdn) return flows::FlowOptions(mdn_options);
  return flows::FlowOptions(flow_options);
}

void Certificate::set_estimator(const flows::Flow& f) {
  flow = f.maf();
  nsf = f.nsf();
  mdn = f.mdn();
  if (flow) flow_options = flow->options();
  if (nsf) nsf_options = nsf->options();
  if (mdn) mdn_options = mdn->options();
}

Posterior Certificate::MakePosterior() const {
  return Posterior(estimator(), BoxUniform(space), sampling);
}

at::Tensor Certificate::condition_tensor() const {
  return at::tensor(condition, at::kDouble).to(at::kFloat);
}

void SaveCertificate(const Certificate& certificate, const std::string& path) {
  if (!certificate.flow && !certificate.nsf && !certificate.mdn)
    throw std::invalid_argument("SaveCertificate: the certificate has no flow");
  if (certificate.flow && certificate.nsf)
    throw std::invalid_argument("SaveCertificate: the certificate has both a MAF and an NSF");
  if (certificate.mdn && (certificate.flow || certificate.nsf))
    throw std::invalid_argument("SaveCertificate: the certificate has an MDN and another flow");
  CheckSupport(certificate);
  torch::serialize::OutputArchive archive;
  archive.write("format", c10::IValue(std::string(kFormatTag)));
  // The oldest version that can hold this file (certificate.h), so that older
  // readers keep reading what they can.
  const int64_t version = certificate.nsf || certificate.mdn      ? kCertificateFormatVersion
                          : certificate.flow->options().bounded() ? int64_t{2}
                                                                  : int64_t{1};
  archive.write("format_version", c10::IValue(version));
  archive.write("metadata", c10::IValue(MetadataYaml(certificate)));
  torch::serialize::OutputArchive flow_archive;
  certificate.estimator()->save(flow_archive);
  archive.write("flow", flow_archive);
  io::SaveVerifiedArchive(archive, path);
}

// The whole loader; LoadCertificate adds the path to yaml-cpp's own errors.
static Certificate ReadCertificate(const std::string& path) {
  if (!std::filesystem::exists(path))
    throw std::runtime_error(path + ": certificate file not found");
  // Checks the integrity record (io/verified_archive.h) before anything is parsed.
  torch::serialize::InputArchive archive =
      io::LoadVerifiedArchive(path, "not an ivpost certificate").archive;
  c10::IValue format, version, metadata;
  try {
    archive.read("format", format);
    archive.read("format_version", version);
    archive.read("metadata", metadata);
  } catch (const std::exception&) {  // c10::Error, or jit errors for missing attributes
    throw std::runtime_error(path + ": not an ivpost certificate (missing keys)");
  }
  if (!format.isString() || format.toStringRef() != kFormatTag) {
    throw std::runtime_error(path + ": not an ivpost certificate (format tag missing)");
  }
  if (!version.isInt() || version.toInt() > kCertificateFormatVersion) {
    throw std::runtime_error(path + ": certificate format version " +
                             (version.isInt() ? std::to_string(version.toInt()) : "?") +
                             " is newer than this ivpost reads (" +
                             std::to_string(kCertificateFormatVersion) + ")");
  }
  YAML::Node meta;
  try {
    meta = YAML::Load(metadata.toStringRef());
  } catch (const YAML::Exception& e) {
    throw std::runtime_error(path + ": certificate metadata is not valid YAML: " + e.what());
  }
  Certificate c;
  std::vector<std::string> names;
  std::vector<double> low, high;
  for (const auto& p : meta["parameters"]) {
    names.push_back(Get<std::string>(p, "name", path));
    low.push_back(Get<double>(p, "low", path));
    high.push_back(Get<double>(p, "high", path));
  }
  try {
    c.space = ParameterSpace(names, low, high);
  } catch (const std::invalid_argument& e) {
    throw std::runtime_error(path + ": " + e.what());
  }
  c.condition = Get<std::vector<double>>(meta, "condition", path);
  c.context_names = Get<std::vector<std::string>>(meta, "context_names", path);
  const YAML::Node f = meta["flow"];
  if (!f) throw std::runtime_error(path + ": certificate metadata lacks 'flow'");
  // Absent before version 3: those flows are all MAFs.
  const std::string type = f["type"] ? Get<std::string>(f, "type", path) : "maf";
  if (type != "maf" && type != "nsf" && type != "mdn") {
    throw std::runtime_error(path + ": certificate metadata flow.type is '" + type +
                             "'; expected maf, nsf or mdn");
  }
  const bool is_nsf = type == "nsf", is_mdn = type == "mdn";
  if (is_mdn) {
    c.mdn_options = flows::MdnOptions(Get<int64_t>(f, "features", path),
                                      Get<int64_t>(f, "context_features", path))
                        .hidden(Get<int64_t>(f, "hidden", path))
                        .components(Get<int64_t>(f, "components", path))
                        .seed(Get<uint64_t>(f, "seed", path));
  } else if (is_nsf) {
    c.nsf_options = flows::NsfOptions(Get<int64_t>(f, "features", path),
                                      Get<int64_t>(f, "context_features", path))
                        .hidden(Get<int64_t>(f, "hidden", path))
                        .transforms(Get<int64_t>(f, "transforms", path))
                        .bins(Get<int64_t>(f, "bins", path))
                        .tail_bound(Get<double>(f, "tail_bound", path))
                        .blocks(Get<int64_t>(f, "blocks", path))
                        .context_layers(Get<int64_t>(f, "context_layers", path))
                        .lu_linear(Get<bool>(f, "lu_linear", path))
                        .seed(Get<uint64_t>(f, "seed", path));
  } else {
    c.flow_options = flows::MafOptions(Get<int64_t>(f, "features", path),
                                       Get<int64_t>(f, "context_features", path))
                         .hidden(Get<int64_t>(f, "hidden", path))
                         .transforms(Get<int64_t>(f, "transforms", path))
                         .blocks(Get<int64_t>(f, "blocks", path))
                         .batch_norm(Get<bool>(f, "batch_norm", path))
                         .seed(Get<uint64_t>(f, "seed", path));
  }
  // Absent in version 1 files: those flows are all unbounded.
  const std::string support = f["support"] ? Get<std::string>(f, "support", path) : "unbounded";
  if (support == "box") {
    if (is_mdn) {
      c.mdn_options.support_low(c.space.low()).support_high(c.space.high());
    } else if (is_nsf) {
      c.nsf_options.support_low(c.space.low()).support_high(c.space.high());
    } else {
      c.flow_options.support_low(c.space.low()).support_high(c.space.high());
    }
  } else if (support != "unbounded") {
    throw std::runtime_error(path + ": certificate metadata flow.support is '" + support +
                             "'; expected box or unbounded");
  }
  const flows::FlowOptions options = is_mdn   ? flows::FlowOptions(c.mdn_options)
                                     : is_nsf ? flows::FlowOptions(c.nsf_options)
                                              : flows::FlowOptions(c.flow_options);
  if (options.features() != c.space.dim() ||
      options.context_features() != static_cast<int64_t>(c.condition.size())) {
    throw std::runtime_error(path +
                             ": certificate flow dimensions do not match its parameters / r*");
  }
  if (const YAML::Node s = meta["sampling"]) {
    c.sampling.max_batch = Get<int64_t>(s, "max_batch", path);
    c.sampling.warn_acceptance = Get<double>(s, "warn_acceptance", path);
    c.sampling.max_proposals = Get<int64_t>(s, "max_proposals", path);
    c.sampling.max_seconds = Get<double>(s, "max_seconds", path);
  }
  if (const YAML::Node p = meta["provenance"]) {
    c.provenance.name = Get<std::string>(p, "name", path);
    c.provenance.spec_hash = Get<std::string>(p, "spec_hash", path);
    c.provenance.seed = Get<uint64_t>(p, "seed", path);
    c.provenance.rounds = Get<int64_t>(p, "rounds", path);
    c.provenance.simulations = Get<int64_t>(p, "simulations", path);
    c.provenance.simulator = Get<std::string>(p, "simulator", path);
    c.provenance.created = Get<std::string>(p, "created", path);
    c.provenance.ivpost_version = Get<std::string>(p, "ivpost_version", path);
  }
  // Optional (certificates written before it existed lack it: unknown).
  if (const YAML::Node k = meta["calibration"]) {
    c.calibration.prior_success_rate = Get<double>(k, "prior_success_rate", path);
    c.calibration.prior_simulations = Get<int64_t>(k, "prior_simulations", path);
  }
  // The spec's bounds (experiment/spec.cc: transforms and hidden >= 1, blocks
  // >= 0); a zero width made LibTorch's Linear throw a multi-line c10::Error
  // (found by fuzz_certificate, fuzz/regressions/certificate/zero_hidden).
  const auto& fo = c.flow_options;
  if (is_mdn) {
    CheckMdnOptions(c.mdn_options, path);
  } else if (is_nsf) {
    CheckNsfOptions(c.nsf_options, path);
  } else if (fo.hidden() < 1 || fo.transforms() < 1 || fo.blocks() < 0) {
    throw std::runtime_error(
        path + ": certificate metadata flow has hidden " + std::to_string(fo.hidden()) +
        ", transforms " + std::to_string(fo.transforms()) + ", blocks " +
        std::to_string(fo.blocks()) + "; expected hidden >= 1, transforms >= 1, blocks >= 0");
  }
  try {
    if (is_mdn) {
      try {
        c.mdn = flows::Mdn(c.mdn_options);
      } catch (const std::invalid_argument& e) {  // MdnImpl's own checks
        throw std::runtime_error(path + ": certificate flow options are invalid: " + e.what());
      }
    } else if (is_nsf) {
      try {
        c.nsf = flows::Nsf(c.nsf_options);
      } catch (const std::invalid_argument& e) {  // NsfImpl's own checks
        throw std::runtime_error(path + ": certificate flow options are invalid: " + e.what());
      }
    } else {
      c.flow = flows::Maf(c.flow_options);
    }
  } catch (const c10::Error& e) {
    throw std::runtime_error(path +
                             ": certificate flow options are invalid: " + io::ErrorFirstLine(e));
  } catch (const std::bad_alloc&) {
    throw std::runtime_error(path + ": certificate flow options ask for more memory than there is");
  }
  // torch's Module::load replaces each tensor with the file's, whatever its
  // shape. The options (metadata) fix every parameter's and buffer's shape: a
  // file whose tensors disagree with them (an MDN's heads are viewed as [K, D]
  // and [K, D, D], a MAF's masks and weights must agree with its theta and
  // context sizes) is refused here, naming the tensor, rather than failing or
  // misreading at the first log_prob.
  std::vector<std::pair<std::string, std::vector<int64_t>>> expected_shapes;
  for (const auto& p : c.estimator()->named_parameters()) {
    expected_shapes.emplace_back(p.key(), p.value().sizes().vec());
  }
  for (const auto& b : c.estimator()->named_buffers()) {
    expected_shapes.emplace_back(b.key(), b.value().sizes().vec());
  }
  try {
    torch::serialize::InputArchive flow_archive;
    archive.read("flow", flow_archive);
    c.estimator()->load(flow_archive);
  } catch (const c10::Error& e) {
    throw std::runtime_error(path + ": certificate flow weights do not match its options: " +
                             e.what_without_backtrace());
  } catch (const std::exception& e) {
    throw std::runtime_error(path +
                             ": certificate flow weights do not match its options: " + e.what());
  }
  {
    const auto parameters = c.estimator()->named_parameters();
    const auto buffers = c.estimator()->named_buffers();
    for (const auto& [key, shape] : expected_shapes) {
      const at::Tensor* t = parameters.find(key);
      if (t == nullptr) t = buffers.find(key);
      if (t == nullptr || t->sizes().vec() != shape) {
        throw std::runtime_error(
            path + ": certificate flow weights do not match its options: " + key + " has shape " +
            (t == nullptr ? std::string("none") : util::ShapeString(t->sizes())) + ", expected " +
            util::ShapeString(shape));
      }
    }
  }
  c.estimator()->eval();
  RequireFiniteContents(c, path);
  return c;
}

Certificate LoadCertificate(const std::string& path) {
  try {
    return ReadCertificate(path);
  } catch (const YAML::Exception& e) {
    // Get() names a missing key or a wrong type; a node of the wrong kind (a
    // map where a sequence belongs) throws from yaml-cpp's own accessors, and
    // its message would not name the file (fuzz_certificate).
    throw std::runtime_error(path + ": certificate metadata is malformed: " + e.what());
  }
}

}  // namespace ivpost::inference

// Fuzzes io's TensorBoard event reader (ivpost/io/tfevents.h): ReadRecords on
// the input as an event file, DecodeEvent on every record it returns, and
// DecodeEvent on the raw input too (the CRCs would otherwise keep most
// mutations away from the decoder). The rule is fuzz_support.h's: success or
// a std::exception with a message (ReadRecords' start with the path).
#include <string>
#include <vector>

#include "fuzz/fuzz_support.h"
#include "ivpost/io/tfevents.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  const std::string bytes(reinterpret_cast<const char*>(data), size);
  const std::string path = ivpost::fuzz::Scratch().Write("events.out.tfevents.0.fuzz", bytes);

  std::vector<std::string> records;
  ivpost::fuzz::ExpectCleanOutcome({/*one_line=*/true, /*prefixes=*/{path + ": "}},
                                   [&] { records = ivpost::io::ReadRecords(path); });
  for (const std::string& record : records) {
    ivpost::fuzz::ExpectCleanOutcome({}, [&] { ivpost::io::DecodeEvent(record); });
  }
  ivpost::fuzz::ExpectCleanOutcome({}, [&] { ivpost::io::DecodeEvent(bytes); });
  return 0;
}

// The translation unit of ivpost_pch: CMake builds the precompiled header
// (pch.h) for this target, and every other target reuses it (REUSE_FROM).

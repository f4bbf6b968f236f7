# ctest's fuzz_parser_10s where the libFuzzer target could not be configured: fail, saying why
# (CMakeLists.txt passes the reason as WHY).
message(FATAL_ERROR "the parser was not fuzzed: ${WHY}")

# proteus_fb: the C99 side of the proteus-edge serial protocol. `make test-c` at the repository
# root configures this with Ninja, builds it and runs ctest.
cmake_minimum_required(VERSION 3.16)
project(proteus_fb C)

set(CMAKE_C_STANDARD 99)
set(CMAKE_C_STANDARD_REQUIRED ON)
set(CMAKE_C_EXTENSIONS OFF)

option(PFB_SANITIZE "Build with AddressSanitizer and UBSan (the test build)" ON)
set(PFB_WARNINGS -Wall -Wextra -Werror -Wpedantic -Wconversion -Wshadow -Wstrict-prototypes
    -Wmissing-prototypes)
set(PFB_SAN -fsanitize=address,undefined -fno-sanitize-recover=all -fno-omit-frame-pointer)

add_library(proteus_fb STATIC src/proteus_fb.c)
target_include_directories(proteus_fb PUBLIC include)
target_compile_options(proteus_fb PRIVATE ${PFB_WARNINGS})
if(PFB_SANITIZE)
  target_compile_options(proteus_fb PUBLIC ${PFB_SAN})
  target_link_options(proteus_fb PUBLIC ${PFB_SAN})
endif()

# The library as firmware would compile it: optimized, freestanding, no sanitizers. A test checks
# that the object needs nothing from outside but memcpy/memset.
add_library(proteus_fb_freestanding OBJECT src/proteus_fb.c)
target_include_directories(proteus_fb_freestanding PRIVATE include)
target_compile_options(proteus_fb_freestanding PRIVATE ${PFB_WARNINGS} -Os -ffreestanding)

add_executable(test_proteus_fb tests/test_proteus_fb.c)
target_link_libraries(test_proteus_fb PRIVATE proteus_fb)
target_compile_options(test_proteus_fb PRIVATE -Wall -Wextra -Werror)

add_executable(pfb_encode_demo tools/pfb_encode_demo.c)
target_link_libraries(pfb_encode_demo PRIVATE proteus_fb)
target_compile_options(pfb_encode_demo PRIVATE -Wall -Wextra -Werror)

add_executable(pfb_bench tools/pfb_bench.c)
target_link_libraries(pfb_bench PRIVATE proteus_fb)
target_compile_options(pfb_bench PRIVATE -Wall -Wextra -Werror)

add_executable(example_firmware example/firmware_main.c example/hal_host.c example/host_main.c)
target_link_libraries(example_firmware PRIVATE proteus_fb)
target_compile_options(example_firmware PRIVATE ${PFB_WARNINGS})

enable_testing()
foreach(name crc cobs golden_decode_reencode golden_rejects newer_minor stream_resync
             oversize_bit_flips seq_gaps encoder)
  add_test(NAME unit_${name} COMMAND test_proteus_fb ${name})
endforeach()

add_test(NAME freestanding_symbols
         COMMAND ${CMAKE_COMMAND} -DNM=${CMAKE_NM} "-DOBJECTS=$<TARGET_OBJECTS:proteus_fb_freestanding>"
                 -P ${CMAKE_CURRENT_SOURCE_DIR}/tests/check_symbols.cmake)

# The library as a microcontroller builds it: cross-built for Cortex-M0+ and Cortex-M4 with
# arm-none-eabi-gcc (`make sysdeps` installs it), failing above the footprint budget that
# PROTOCOL.md states, and failing (not skipped) where the cross compiler is missing.
find_program(PFB_ARM_CC arm-none-eabi-gcc DOC "cross compiler for the Cortex-M footprint test")
add_test(NAME mcu_footprint
         COMMAND ${CMAKE_COMMAND} -DCC=${PFB_ARM_CC} -DSRC=${CMAKE_CURRENT_SOURCE_DIR}
                 -DOUT=${CMAKE_CURRENT_BINARY_DIR}/mcu -P ${CMAKE_CURRENT_SOURCE_DIR}/mcu/footprint.cmake)

# The example firmware replays the golden frames (with garbage between them) from a file.
add_test(NAME golden_stream_write
         COMMAND test_proteus_fb --write-stream ${CMAKE_CURRENT_BINARY_DIR}/golden_stream.bin)
set_tests_properties(golden_stream_write PROPERTIES FIXTURES_SETUP golden_stream)
add_test(NAME example_firmware
         COMMAND example_firmware ${CMAKE_CURRENT_BINARY_DIR}/golden_stream.bin
                 ${CMAKE_CURRENT_BINARY_DIR}/example_tx.bin)
set_tests_properties(example_firmware PROPERTIES FIXTURES_REQUIRED golden_stream
  PASS_REGULAR_EXPRESSION "summary frames_ok=17 crc_errors=[0-9]+ framing_errors=[0-9]+ unknown_types=0 malformed=0 oversize=0")

# libFuzzer needs clang (`make sysdeps` installs it). The fuzz target is built and fuzzed for
# 10 s as a test; `make fuzz` runs it longer. Where clang is missing or cannot build a libFuzzer
# program, ctest fails the fuzz test with the reason rather than leaving it out. PFB_FUZZ=OFF
# (a firmware-only build) is the one way to go without it.
option(PFB_FUZZ "Build the libFuzzer target and fuzz the parser for 10 s in ctest" ON)
if(PFB_FUZZ)
  find_program(PFB_CLANG NAMES clang clang-19 clang-18 clang-17 clang-16 clang-15 clang-14
               DOC "clang that builds the libFuzzer target")
  set(PFB_FUZZ_PROBLEM "")
  if(NOT PFB_CLANG OR NOT EXISTS "${PFB_CLANG}")
    set(PFB_FUZZ_PROBLEM "clang not found (PFB_CLANG=${PFB_CLANG}); `make sysdeps` installs it")
  else()
    # A clang without compiler-rt's libFuzzer fails here, at configure time, not mid-build.
    set(probe ${CMAKE_CURRENT_BINARY_DIR}/fuzz_probe)
    file(WRITE ${probe}.c "#include <stddef.h>\n#include <stdint.h>\n"
         "int LLVMFuzzerTestOneInput(const uint8_t *d, size_t n);\n"
         "int LLVMFuzzerTestOneInput(const uint8_t *d, size_t n) { (void)d; (void)n; return 0; }\n")
    execute_process(COMMAND ${PFB_CLANG} -fsanitize=fuzzer,address,undefined ${probe}.c -o ${probe}
                    RESULT_VARIABLE probe_rc ERROR_VARIABLE probe_err OUTPUT_QUIET)
    if(NOT probe_rc EQUAL 0)
      string(STRIP "${probe_err}" probe_err)
      string(REGEX REPLACE "[\n;]+" " | " probe_err "${probe_err}")   # one ctest argument
      set(PFB_FUZZ_PROBLEM "${PFB_CLANG} cannot build a libFuzzer program: ${probe_err}")
    endif()
  endif()
endif()
if(PFB_FUZZ AND PFB_FUZZ_PROBLEM)
  message(WARNING "the libFuzzer target is not built and ctest's fuzz_parser_10s will fail: "
                  "${PFB_FUZZ_PROBLEM}")
  add_test(NAME fuzz_parser_10s COMMAND ${CMAKE_COMMAND} "-DWHY=${PFB_FUZZ_PROBLEM}"
           -P ${CMAKE_CURRENT_SOURCE_DIR}/fuzz/unavailable.cmake)
elseif(PFB_FUZZ)
  set(PFB_FUZZ_BIN ${CMAKE_CURRENT_BINARY_DIR}/pfb_fuzz)
  add_custom_command(
    OUTPUT ${PFB_FUZZ_BIN}
    COMMAND ${PFB_CLANG} -std=c99 -g -O1 -Wall -Wextra -Werror
            -fsanitize=fuzzer,address,undefined -fno-sanitize-recover=all
            -I${CMAKE_CURRENT_SOURCE_DIR}/include
            ${CMAKE_CURRENT_SOURCE_DIR}/src/proteus_fb.c
            ${CMAKE_CURRENT_SOURCE_DIR}/fuzz/fuzz_parser.c -o ${PFB_FUZZ_BIN}
    DEPENDS src/proteus_fb.c fuzz/fuzz_parser.c include/proteus_fb.h
    COMMENT "Building the libFuzzer target with ${PFB_CLANG}")
  add_custom_target(fuzz_build ALL DEPENDS ${PFB_FUZZ_BIN})
  set(PFB_CORPUS ${CMAKE_CURRENT_BINARY_DIR}/fuzz_corpus)
  add_test(NAME fuzz_seeds_write COMMAND ${CMAKE_COMMAND} -E make_directory ${PFB_CORPUS})
  add_test(NAME fuzz_seeds_fill COMMAND test_proteus_fb --write-seeds ${PFB_CORPUS})
  set_tests_properties(fuzz_seeds_write PROPERTIES FIXTURES_SETUP fuzz_dir)
  set_tests_properties(fuzz_seeds_fill PROPERTIES FIXTURES_REQUIRED fuzz_dir FIXTURES_SETUP fuzz_seeds)
  add_test(NAME fuzz_parser_10s COMMAND ${PFB_FUZZ_BIN} -max_total_time=10 -seed=1 -print_final_stats=1 ${PFB_CORPUS})
  set_tests_properties(fuzz_parser_10s PROPERTIES FIXTURES_REQUIRED fuzz_seeds TIMEOUT 60)
else()
  message(STATUS "PFB_FUZZ=OFF: no libFuzzer target and no fuzz test")
endif()

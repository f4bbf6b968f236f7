# ctest's mcu_footprint: cross-builds the library for Cortex-M0+ and Cortex-M4 with
# arm-none-eabi-gcc (-Os, freestanding, warnings as errors), measures it with arm-none-eabi-size
# and fails above the budget that firmware_bridge/PROTOCOL.md states, or when the cross
# compiler is missing (`make sysdeps` installs it). Called with -DCC=... -DSRC=... -DOUT=...
#
# Two things are measured per target:
#   library:  src/proteus_fb.c as one object, every function of the API (the upper bound);
#   firmware: mcu/footprint_main.c linked with the library, newlib-nano and libgcc with
#             --gc-sections: what a controller that parses poses and sends commands pays.

# flash = text + data (text includes .rodata), RAM = data + bss; bytes.
set(BUDGET_LIBRARY_FLASH 2048)
set(BUDGET_LIBRARY_RAM 0)        # the library keeps no state: the caller owns the parser
set(BUDGET_FIRMWARE_FLASH 2560)
set(BUDGET_FIRMWARE_RAM 256)

set(TARGETS cortex-m0plus cortex-m4)
set(FLAGS_cortex-m0plus -mcpu=cortex-m0plus -mthumb)
set(FLAGS_cortex-m4 -mcpu=cortex-m4 -mthumb -mfloat-abi=hard -mfpu=fpv4-sp-d16)
set(CFLAGS -std=c99 -Os -ffreestanding -ffunction-sections -fdata-sections
    -Wall -Wextra -Werror -Wpedantic -Wconversion -Wshadow -Wstrict-prototypes
    -Wmissing-prototypes -I${SRC}/include)
# memcpy/memset: what the header promises from <string.h>; the rest are libgcc's helpers
# (Thumb-1 switch tables, EABI arithmetic), part of the compiler, not of a C library.
set(ALLOWED_UNDEFINED "^(memcpy|memset|memmove|__gnu_thumb1_case_[a-z0-9]+|__aeabi_[a-z0-9]+)$")

function(run)
  execute_process(COMMAND ${ARGN} RESULT_VARIABLE rc OUTPUT_VARIABLE out ERROR_VARIABLE err)
  if(NOT rc EQUAL 0)
    string(REPLACE ";" " " cmd "${ARGN}")
    message(FATAL_ERROR "failed (${rc}): ${cmd}\n${out}${err}")
  endif()
  set(out "${out}" PARENT_SCOPE)
endfunction()

# text/data/bss of one file from arm-none-eabi-size's Berkeley format.
function(measure file prefix)
  run(${SIZE} -B ${file})
  string(REGEX MATCH "\n *([0-9]+)[ \t]+([0-9]+)[ \t]+([0-9]+)" row "${out}")
  if(NOT row)
    message(FATAL_ERROR "cannot read arm-none-eabi-size output for ${file}:\n${out}")
  endif()
  math(EXPR flash "${CMAKE_MATCH_1} + ${CMAKE_MATCH_2}")
  math(EXPR ram "${CMAKE_MATCH_2} + ${CMAKE_MATCH_3}")
  set(${prefix}_flash ${flash} PARENT_SCOPE)
  set(${prefix}_ram ${ram} PARENT_SCOPE)
  set(${prefix}_sizes "text ${CMAKE_MATCH_1}, data ${CMAKE_MATCH_2}, bss ${CMAKE_MATCH_3}"
      PARENT_SCOPE)
endfunction()

if(NOT CC OR NOT EXISTS "${CC}")
  message(FATAL_ERROR "the library was not cross-built for Cortex-M: arm-none-eabi-gcc not "
                      "found (CC=${CC}); `make sysdeps` installs gcc-arm-none-eabi")
endif()
string(REGEX REPLACE "gcc$" "size" SIZE "${CC}")
string(REGEX REPLACE "gcc$" "nm" NM "${CC}")
foreach(tool SIZE NM)
  if(NOT EXISTS "${${tool}}")
    message(FATAL_ERROR "${${tool}} not found beside ${CC} (package binutils-arm-none-eabi)")
  endif()
endforeach()

run(${CC} -print-file-name=nano.specs)
if(NOT out MATCHES "/")
  message(FATAL_ERROR "newlib-nano not found beside ${CC} (nano.specs); the firmware link needs "
                      "its memcpy/memset: apt-get install libnewlib-arm-none-eabi")
endif()

# The library's own includes must stay within what its header states.
file(STRINGS ${SRC}/src/proteus_fb.c includes REGEX "^#include")
file(STRINGS ${SRC}/include/proteus_fb.h header_includes REGEX "^#include")
foreach(line ${includes} ${header_includes})
  if(NOT line MATCHES "^#include [<\"](proteus_fb\\.h|stdint\\.h|stddef\\.h|string\\.h)[>\"]")
    message(FATAL_ERROR "the library includes more than <stdint.h>, <stddef.h>, <string.h>: ${line}")
  endif()
endforeach()

file(MAKE_DIRECTORY ${OUT})
run(${CC} --version)
string(REGEX MATCH "^[^\n]*" version "${out}")
set(failures "")
set(rows "")
foreach(target ${TARGETS})
  set(obj ${OUT}/proteus_fb-${target}.o)
  set(elf ${OUT}/footprint-${target}.elf)
  run(${CC} ${FLAGS_${target}} ${CFLAGS} -c ${SRC}/src/proteus_fb.c -o ${obj})
  run(${CC} ${FLAGS_${target}} ${CFLAGS} ${SRC}/src/proteus_fb.c ${SRC}/mcu/footprint_main.c
      -nostartfiles -specs=nano.specs -Wl,--gc-sections -Wl,-e,pfb_footprint_entry
      -Wl,--fatal-warnings -o ${elf})

  run(${NM} -u ${obj})
  string(REGEX MATCHALL "U [A-Za-z0-9_]+" undefined "${out}")
  foreach(sym ${undefined})
    string(REPLACE "U " "" sym "${sym}")
    if(NOT sym MATCHES "${ALLOWED_UNDEFINED}")
      list(APPEND failures "${target}: the library needs ${sym}, beyond memcpy/memset and libgcc")
    endif()
  endforeach()

  measure(${obj} lib)
  measure(${elf} fw)
  message(STATUS "${target} library  (${lib_sizes}): flash ${lib_flash} B, RAM ${lib_ram} B")
  message(STATUS "${target} firmware (${fw_sizes}): flash ${fw_flash} B, RAM ${fw_ram} B")
  foreach(what LIBRARY FIRMWARE)
    string(TOLOWER ${what} name)
    if(name STREQUAL "library")
      set(f ${lib_flash})
      set(r ${lib_ram})
    else()
      set(f ${fw_flash})
      set(r ${fw_ram})
    endif()
    if(f GREATER BUDGET_${what}_FLASH)
      list(APPEND failures "${target} ${name}: flash ${f} B over the ${BUDGET_${what}_FLASH} B budget")
    endif()
    if(r GREATER BUDGET_${what}_RAM)
      list(APPEND failures "${target} ${name}: RAM ${r} B over the ${BUDGET_${what}_RAM} B budget")
    endif()
  endforeach()
  string(APPEND rows "| ${target} | ${lib_flash} | ${lib_ram} | ${fw_flash} | ${fw_ram} |\n")
endforeach()

message(STATUS "${version}; the rows of PROTOCOL.md's footprint table:\n${rows}")
if(failures)
  string(REPLACE ";" "\n  " failures "${failures}")
  message(FATAL_ERROR "footprint check failed:\n  ${failures}")
endif()

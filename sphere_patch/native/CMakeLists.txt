# The native exact-mode shape plugin (spherepatch_native), built against the installed
# Mitsuba and Dr.Jit wheels; see sphere_patch/native/build.py, which runs this.
cmake_minimum_required(VERSION 3.20)
project(spherepatch_native CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_POSITION_INDEPENDENT_CODE ON)
set(CMAKE_CXX_VISIBILITY_PRESET hidden)

# Passed by build.py: the wheels' site-packages folders and the variants to build.
set(MI_ROOT "" CACHE PATH "site-packages/mitsuba")
set(DRJIT_ROOT "" CACHE PATH "site-packages/drjit")
set(NANOBIND_ROOT "" CACHE PATH "site-packages/nanobind")
set(SP_VARIANTS "llvm_ad_rgb;scalar_rgb" CACHE STRING "Mitsuba variants to compile")
set(SP_OUTPUT_DIR "${CMAKE_BINARY_DIR}/plugins" CACHE PATH "where the library goes (a plugins/ folder)")

find_package(drjit REQUIRED CONFIG PATHS "${DRJIT_ROOT}/cmake/drjit" NO_DEFAULT_PATH)

# The wheel's own mitsubaConfig.cmake names a libjpeg in the wheel's build folder: import
# libmitsuba.so ourselves.
add_library(mitsuba_wheel SHARED IMPORTED)
set_target_properties(mitsuba_wheel PROPERTIES
    IMPORTED_LOCATION "${MI_ROOT}/libmitsuba.so"
    INTERFACE_INCLUDE_DIRECTORIES "${MI_ROOT}/include")

# The C++ types of each variant, as Mitsuba's config.h spells them.
set(SP_LLVM "dr::DiffArray<JitBackend::LLVM, float>")
set(SP_TYPES_scalar_rgb "float" "Color<float, 3>")
set(SP_TYPES_scalar_spectral "float" "Spectrum<float, 4>")
set(SP_TYPES_scalar_spectral_polarized "float" "MuellerMatrix<Spectrum<float, 4>>")
set(SP_TYPES_llvm_ad_rgb "${SP_LLVM}" "Color<${SP_LLVM}, 3>")
set(SP_TYPES_llvm_ad_mono "${SP_LLVM}" "Color<${SP_LLVM}, 1>")
set(SP_TYPES_llvm_ad_mono_polarized "${SP_LLVM}" "MuellerMatrix<Color<${SP_LLVM}, 1>>")
set(SP_TYPES_llvm_ad_spectral "${SP_LLVM}" "Spectrum<${SP_LLVM}, 4>")
set(SP_TYPES_llvm_ad_spectral_polarized "${SP_LLVM}" "MuellerMatrix<Spectrum<${SP_LLVM}, 4>>")

add_library(spherepatch_native MODULE src/plugin.cpp)
set(inc "")
foreach(variant IN LISTS SP_VARIANTS)
    if(NOT DEFINED SP_TYPES_${variant})
        message(FATAL_ERROR "spherepatch_native: no CPU variant named ${variant}")
    endif()
    list(GET SP_TYPES_${variant} 0 float_t)
    list(GET SP_TYPES_${variant} 1 spectrum_t)
    # One translation unit per variant: each compiles in seconds, and they build in parallel.
    set(tu "${CMAKE_CURRENT_BINARY_DIR}/variant_${variant}.cpp")
    file(CONFIGURE OUTPUT "${tu}" CONTENT
"#define SP_VARIANT_NAME ${variant}
#define SP_FLOAT ${float_t}
#define SP_SPECTRUM ${spectrum_t}
#include \"variant.inl\"
")
    target_sources(spherepatch_native PRIVATE "${tu}")
    string(APPEND inc "SP_VARIANT(${variant})\n")
endforeach()
file(CONFIGURE OUTPUT "${CMAKE_CURRENT_BINARY_DIR}/variants.inc" CONTENT "${inc}")
set(SP_BUILD_INFO "" CACHE STRING "what the library was built against (build.py)")
target_compile_definitions(spherepatch_native PRIVATE "SP_BUILD_INFO=\"${SP_BUILD_INFO}\"")
target_include_directories(spherepatch_native PRIVATE src "${CMAKE_CURRENT_BINARY_DIR}"
    "${NANOBIND_ROOT}/include" "${NANOBIND_ROOT}/ext/robin_map/include")
# As the wheel was built: these change class layouts.
target_compile_definitions(spherepatch_native PRIVATE
    MI_ENABLE_LLVM=1 MI_ENABLE_CUDA=1 MI_ENABLE_EMBREE=1 MI_ENABLE_AUTODIFF=1)
# The wheel's instruction set (AVX2, FMA, F16C, BMI2; no AVX-512): other settings gave
# wrong hits, NaNs and crashes.
target_compile_options(spherepatch_native PRIVATE -march=haswell -O3 -fno-math-errno)
target_link_libraries(spherepatch_native PRIVATE mitsuba_wheel drjit drjit-core drjit-extra nanothread)
set_target_properties(spherepatch_native PROPERTIES PREFIX ""
    LIBRARY_OUTPUT_DIRECTORY "${SP_OUTPUT_DIR}"
    BUILD_RPATH "${MI_ROOT};${DRJIT_ROOT}")

cmake_minimum_required(VERSION 3.25)
project(diffclone LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 20)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)
set(CMAKE_EXPORT_COMPILE_COMMANDS ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release CACHE STRING "Build type" FORCE)
endif()

option(DIFFCLONE_SANITIZE "Build with AddressSanitizer and UBSan" OFF)
option(DIFFCLONE_BUILD_TESTS "Build the tests" ON)
option(DIFFCLONE_BUILD_BENCH "Build the benchmarks" ON)

add_compile_options(-Wall -Wextra)
# x86-64-v3 (AVX2 + FMA) is the floor for the maths; wider kernels are picked at run time.
set(DIFFCLONE_ARCH_FLAGS "-march=x86-64-v3" CACHE STRING "Target ISA flags for all code")
separate_arguments(_arch_flags UNIX_COMMAND "${DIFFCLONE_ARCH_FLAGS}")
add_compile_options(${_arch_flags})
if(DIFFCLONE_SANITIZE)
  add_compile_options(-fsanitize=address,undefined -fno-omit-frame-pointer -fno-sanitize-recover=undefined)
  add_link_options(-fsanitize=address,undefined)
endif()

find_package(Eigen3 3.4 REQUIRED NO_MODULE)
find_package(absl REQUIRED)
find_package(OpenCV REQUIRED COMPONENTS core imgproc imgcodecs videoio)
find_package(nlohmann_json 3 REQUIRED)
find_package(ZLIB REQUIRED)
find_package(Threads REQUIRED)
# oneDNN (Debian's libdnnl-dev, what PyTorch uses on CPU) runs the encoder's convolutions; it
# ships a CMake config. Without it the encoder falls back to its Eigen path.
option(DIFFCLONE_WITH_DNNL "Use oneDNN for the encoder when found" ON)
if(DIFFCLONE_WITH_DNNL)
  find_package(dnnl CONFIG)
  if(dnnl_FOUND)
    # Debian's oneDNN uses OpenMP threads; the encoder sets their count per call through the
    # OpenMP API, so it links libgomp (without -fopenmp, which would also thread Eigen).
    find_package(OpenMP REQUIRED COMPONENTS CXX)
  else()
    message(STATUS "oneDNN not found: the encoder uses Eigen (scripts/install_deps.sh)")
  endif()
endif()

# The network side: gRPC 1.51 + Protobuf 3.21 (CMake configs from Debian), prometheus-cpp 1.0
# for the metrics, cpp-httplib for their endpoint (pkg-config only).
find_package(Protobuf REQUIRED)
find_package(gRPC CONFIG REQUIRED)
find_package(prometheus-cpp CONFIG REQUIRED)
find_package(PkgConfig REQUIRED)
pkg_check_modules(HTTPLIB REQUIRED IMPORTED_TARGET cpp-httplib)

# The simulation: MuJoCo 2.2 from Debian (its CMake config needs libqhull-dev's headers).
find_package(mujoco CONFIG REQUIRED)

# The Python used for the export and reference tools: Debian's, which has python3-torch.
set(DIFFCLONE_PYTHON /usr/bin/python3 CACHE FILEPATH "Python with torch, torchvision and PIL")

add_subdirectory(common)
add_subdirectory(model)
add_subdirectory(proto)
add_subdirectory(server)
add_subdirectory(client)
add_subdirectory(sim_client)
if(DIFFCLONE_BUILD_TESTS)
  enable_testing()
  add_subdirectory(tests)
endif()
if(DIFFCLONE_BUILD_BENCH)
  add_subdirectory(bench)
endif()
include(cmake/install.cmake)  # the container image's contents (deploy/docker/stage.sh)

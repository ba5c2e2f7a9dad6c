find_package(GTest REQUIRED)
find_package(JPEG REQUIRED)
include(GoogleTest)

# Parity fixtures: random DiffClone-format checkpoints, run through the real exporter, with
# PyTorch reference outputs. Made at test time so nothing large is stored in the repository.
set(DIFFCLONE_TESTDATA_DIR ${CMAKE_BINARY_DIR}/testdata CACHE PATH
    "Where the parity fixtures are made (a sanitizer build can share the Release build's)")
set(DIFFCLONE_TESTDATA ${DIFFCLONE_TESTDATA_DIR})
foreach(size tiny full)
  add_test(NAME make_fixtures_${size}
           COMMAND ${DIFFCLONE_PYTHON} ${PROJECT_SOURCE_DIR}/model/python/make_parity_fixtures.py
                   --size ${size} --out ${DIFFCLONE_TESTDATA}/${size}
                   --photos ${CMAKE_CURRENT_SOURCE_DIR}/data/photos)
  set_tests_properties(make_fixtures_${size} PROPERTIES FIXTURES_SETUP fixtures_${size}
                       LABELS "${size};python" TIMEOUT 1800)
endforeach()

# What every test shares (tests/test_util.h: fixtures, temporary folders, free ports), built
# once: with nlohmann/json in its header it costs half a minute a copy under ASan, and it was
# compiled into each of the 27 executables.
add_library(diffclone_test_util STATIC test_util.cc)
target_link_libraries(diffclone_test_util PUBLIC diffclone_common nlohmann_json::nlohmann_json
                      GTest::gtest ZLIB::ZLIB)
target_compile_definitions(diffclone_test_util PRIVATE DIFFCLONE_TESTDATA="${DIFFCLONE_TESTDATA}")

# The harness (tests/harness.h): test servers, the tiny model, the programs of this build.
add_library(diffclone_test_harness STATIC harness.cc)
target_link_libraries(diffclone_test_harness PUBLIC diffclone_server_core diffclone_test_util
                      GTest::gtest)
target_compile_definitions(diffclone_test_harness PRIVATE
  DIFFCLONE_SOURCE_DIR="${PROJECT_SOURCE_DIR}" DIFFCLONE_BINARY_DIR="${CMAKE_BINARY_DIR}")

# Libraries beyond the model core, per test (the rest link diffclone_model only).
set(DIFFCLONE_TEST_LIBS_metrics_test diffclone_metrics)
set(DIFFCLONE_TEST_LIBS_step_planner_test diffclone_server_core)
# preprocess_test writes a many-scan progressive JPEG with libjpeg itself.
set(DIFFCLONE_TEST_LIBS_preprocess_test JPEG::JPEG)
set(DIFFCLONE_TEST_LIBS_loadgen_stats_test diffclone_loadgen_core)
set(DIFFCLONE_TEST_LIBS_pour_env_test diffclone_sim_core)
set(DIFFCLONE_TEST_LIBS_sim_eval_test diffclone_sim_tools diffclone_test_harness)
set(DIFFCLONE_TEST_LIBS_fleet_test diffclone_sim_fleet diffclone_test_harness)
set(DIFFCLONE_TEST_LIBS_server_test diffclone_loadgen_core PkgConfig::HTTPLIB diffclone_test_harness)
set(DIFFCLONE_TEST_LIBS_baselines_server_test diffclone_test_harness)
set(DIFFCLONE_TEST_LIBS_policy_client_test diffclone_client_lib diffclone_test_harness)
set(DIFFCLONE_TEST_LIBS_dataset_test diffclone_dataset)
set(DIFFCLONE_TEST_LIBS_chunk_executor_test diffclone_client_lib)
set(DIFFCLONE_TEST_LIBS_camera_test diffclone_camera)
set(DIFFCLONE_TEST_LIBS_tls_test diffclone_client_lib diffclone_test_harness)
set(DIFFCLONE_TEST_LIBS_auth_test diffclone_client_lib diffclone_test_harness)
set(DIFFCLONE_TEST_LIBS_discovery_test diffclone_client_lib diffclone_test_harness)
set(DIFFCLONE_TEST_LIBS_policy_test diffclone_test_harness)
set(DIFFCLONE_TEST_LIBS_hostile_input_test diffclone_test_harness)
set(DIFFCLONE_TEST_LIBS_robot_test diffclone_robot_core diffclone_sim_bridge diffclone_test_harness)

# What each executable reads of the parity fixtures (tests/fixtures.md). Its cases in suites
# named *Full (full-size models: the ResNet-50 fixtures, the shipped model in closed loop) carry
# the label `full`, read fixtures_full where listed here, and are left out of sanitizer builds;
# every other case reads fixtures_tiny where listed. A case that reads none starts at once.
set(DIFFCLONE_TESTS_READING_TINY auth_test baselines_server_test baselines_test discovery_test
    fleet_test hostile_input_test
    policy_client_test policy_test preprocess_test resnet_test robot_test scheduler_test
    server_test sim_eval_test tls_test unet_test weights_file_test)
set(DIFFCLONE_TESTS_READING_FULL policy_test resnet_test unet_test)
# Cases that take a minute or more on the 2-vCPU machine (label `slow`; `ctest -LE slow` is
# the quick run): whole gtest names, matched exactly.
set(DIFFCLONE_SLOW_CASES PourModel.PoursCompletelyAndSmoothlyThroughTheServerOnFixedSeeds)

string(JOIN ":" slow_filter ${DIFFCLONE_SLOW_CASES})

# One executable per tests/*_test.cc; ctest runs its cases one by one (gtest_discover_tests
# lists them when ctest starts), so the two CPUs share out cases, not files.
file(GLOB DIFFCLONE_TEST_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/*_test.cc)
foreach(src ${DIFFCLONE_TEST_SOURCES})
  get_filename_component(name ${src} NAME_WE)
  add_executable(${name} ${src})
  target_link_libraries(${name} PRIVATE diffclone_model diffclone_common
                        ${DIFFCLONE_TEST_LIBS_${name}} diffclone_test_util GTest::gtest
                        GTest::gtest_main GTest::gmock ZLIB::ZLIB)
  target_compile_definitions(${name} PRIVATE
    DIFFCLONE_TESTDATA="${DIFFCLONE_TESTDATA}"
    DIFFCLONE_SOURCE_DIR="${PROJECT_SOURCE_DIR}"
    DIFFCLONE_BINARY_DIR="${CMAKE_BINARY_DIR}"
    DIFFCLONE_PYTHON="${DIFFCLONE_PYTHON}")
  # gtest_discover_tests takes no list-valued property, so each case needs at most one fixture.
  # A case that GTEST_SKIPs shows as skipped in ctest, not as passed.
  set(small_properties TIMEOUT 900 SKIP_REGULAR_EXPRESSION "\\[  SKIPPED \\]")
  if(name IN_LIST DIFFCLONE_TESTS_READING_TINY)
    list(APPEND small_properties FIXTURES_REQUIRED fixtures_tiny)
  endif()
  set(full_properties LABELS full TIMEOUT 1800 SKIP_REGULAR_EXPRESSION "\\[  SKIPPED \\]")
  if(name IN_LIST DIFFCLONE_TESTS_READING_FULL)
    list(APPEND full_properties FIXTURES_REQUIRED fixtures_full)
  endif()
  # Three disjoint gtest filters: the *Full suites, the slow cases, the rest.
  gtest_discover_tests(${name} TEST_FILTER "*Full.*" TEST_LIST ${name}_full_cases
                       NO_PRETTY_VALUES DISCOVERY_MODE PRE_TEST PROPERTIES ${full_properties})
  if(slow_filter)  # (An empty positive filter would be gtest's "*".)
    gtest_discover_tests(${name} TEST_FILTER "${slow_filter}-*Full.*" TEST_LIST ${name}_slow_cases
                         NO_PRETTY_VALUES DISCOVERY_MODE PRE_TEST PROPERTIES LABELS slow ${small_properties})
  endif()
  gtest_discover_tests(${name} TEST_FILTER "-*Full.*:${slow_filter}" TEST_LIST ${name}_cases
                       NO_PRETTY_VALUES DISCOVERY_MODE PRE_TEST PROPERTIES ${small_properties})
endforeach()

# Tests that run the programs themselves.
add_dependencies(server_test diffclone_infer diffclone_server)
add_dependencies(auth_test diffclone_server)
add_dependencies(tls_test diffclone_loadgen)
add_dependencies(sim_eval_test diffclone_sim)
add_dependencies(fleet_test diffclone_sim)
add_dependencies(robot_test diffclone_robot diffclone_sim)

# The training pipeline end to end, small: record, train, export, serve, evaluate.
add_test(NAME training_smoke_test
         COMMAND bash ${CMAKE_CURRENT_SOURCE_DIR}/training_smoke_test.sh ${CMAKE_BINARY_DIR}
                 ${DIFFCLONE_PYTHON})
set_tests_properties(training_smoke_test PROPERTIES LABELS python TIMEOUT 900)
# The baselines' pipeline, small: train BC, build VINN, export, serve both, evaluate.
add_test(NAME baselines_smoke_test
         COMMAND bash ${CMAKE_CURRENT_SOURCE_DIR}/baselines_smoke_test.sh ${CMAKE_BINARY_DIR}
                 ${DIFFCLONE_PYTHON})
set_tests_properties(baselines_smoke_test PROPERTIES LABELS python TIMEOUT 900)

# The Python side: exporter, reference modules, weights-format writer, safe loading.
add_test(NAME python_tests
         COMMAND ${DIFFCLONE_PYTHON} -m unittest discover -s ${PROJECT_SOURCE_DIR}/model/python/tests
                 -t ${PROJECT_SOURCE_DIR}/model/python)
set_tests_properties(python_tests PROPERTIES LABELS python TIMEOUT 1200)

# scripts/install_deps.sh installs every Debian package the Python code imports and the CMake
# configuration finds, so a fresh machine has what this one has (nothing installed by hand).
add_test(NAME install_deps_test
         COMMAND ${DIFFCLONE_PYTHON} ${CMAKE_CURRENT_SOURCE_DIR}/install_deps_test.py
                 ${PROJECT_SOURCE_DIR} ${CMAKE_BINARY_DIR})
set_tests_properties(install_deps_test PROPERTIES LABELS python TIMEOUT 120)

# diffclone.v1 stays compatible with the robots in the field: buf lint and buf breaking
# (proto/check.sh; buf comes from the npm registry into build/tools on first use).
add_test(NAME proto_check COMMAND bash ${PROJECT_SOURCE_DIR}/proto/check.sh
                                  ${CMAKE_BINARY_DIR}/tools)
set_tests_properties(proto_check PROPERTIES LABELS proto TIMEOUT 600)

# The deployment files (docs/deploy.md). The Kubernetes manifests, deploy/compose.yaml and the
# Dockerfile against the programs' real flags (ports, probes, grace period, selectors):
add_test(NAME deploy_manifests_test
         COMMAND ${DIFFCLONE_PYTHON} ${CMAKE_CURRENT_SOURCE_DIR}/deploy/manifests_test.py
                 ${PROJECT_SOURCE_DIR} ${CMAKE_BINARY_DIR})
set_tests_properties(deploy_manifests_test PROPERTIES LABELS "python;deploy" TIMEOUT 120)
# The image's build steps without a Docker engine: deploy/docker/stage.sh into a scratch prefix
# (a no-op build of this folder when it is up to date), the staged server run as the image's
# ENTRYPOINT/CMD and probed with its HEALTHCHECK, the compose eval job, and every library of each
# image from its deploy/docker/*-packages.txt. The images are a plain Release build, so only here.
if(CMAKE_BUILD_TYPE STREQUAL "Release" AND NOT DIFFCLONE_SANITIZE)
  add_test(NAME image_test
           COMMAND ${DIFFCLONE_PYTHON} ${CMAKE_CURRENT_SOURCE_DIR}/deploy/image_test.py
                   ${PROJECT_SOURCE_DIR} ${CMAKE_BINARY_DIR})
  set_tests_properties(image_test PROPERTIES LABELS "deploy" TIMEOUT 600)
endif()

# The Python client (client/python, package diffclone_client; docs/api.md "Python client"): the
# package staged into the build folder with its stubs generated from proto/ (gen_stubs.py), then
# its tests against this build's diffclone_server, diffclone_infer and diffclone_sim on
# loopback (client/python/tests; unit needs no server, install runs pip offline into a venv).
add_test(NAME python_client_stage
         COMMAND ${DIFFCLONE_PYTHON} ${PROJECT_SOURCE_DIR}/client/python/gen_stubs.py
                 --stage ${CMAKE_BINARY_DIR}/python)
set_tests_properties(python_client_stage PROPERTIES FIXTURES_SETUP python_client
                     LABELS "python;python_client" TIMEOUT 60)
foreach(suite unit client executor example install)
  add_test(NAME python_client_${suite}
           COMMAND ${DIFFCLONE_PYTHON} -m unittest -v test_${suite}
           WORKING_DIRECTORY ${PROJECT_SOURCE_DIR}/client/python/tests)
  set_tests_properties(python_client_${suite} PROPERTIES
    LABELS "python;python_client" TIMEOUT 300 FIXTURES_REQUIRED "python_client;fixtures_tiny"
    ENVIRONMENT "PYTHONPATH=${CMAKE_BINARY_DIR}/python;DIFFCLONE_BUILD_DIR=${CMAKE_BINARY_DIR};DIFFCLONE_TESTDATA=${DIFFCLONE_TESTDATA};DIFFCLONE_SOURCE_DIR=${PROJECT_SOURCE_DIR}")
endforeach()

# Step-level batching's sameness on the portable kernels too (tests/policy_test.cc).
add_test(NAME StepBatching.PortableKernelsGiveTheSameChunks
         COMMAND policy_test --gtest_filter=StepBatching.*)
set_tests_properties(StepBatching.PortableKernelsGiveTheSameChunks PROPERTIES
                     ENVIRONMENT "DIFFCLONE_GEMM=portable" FIXTURES_REQUIRED fixtures_tiny)

# The AVX-512 kernels that widen int8 and bf16 weights at few columns, which the VNNI and
# VDPBF16PS dot kernels take over on CPUs that have them (tests/gemm_test.cc, every dtype).
add_test(NAME GemmTest.WideningKernelsWithoutTheDotInstructions COMMAND gemm_test)
set_tests_properties(GemmTest.WideningKernelsWithoutTheDotInstructions PROPERTIES
                     ENVIRONMENT "DIFFCLONE_INT8_DOT=0;DIFFCLONE_BF16_DOT=0")

find_package(GTest REQUIRED)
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

# Libraries beyond the model core, per test (the rest link diffclone_model only).
set(DIFFCLONE_TEST_LIBS_metrics_test diffclone_metrics)
set(DIFFCLONE_TEST_LIBS_loadgen_stats_test diffclone_loadgen_core)
set(DIFFCLONE_TEST_LIBS_pour_env_test diffclone_sim_core)
set(DIFFCLONE_TEST_LIBS_sim_eval_test diffclone_sim_tools diffclone_server_core)
set(DIFFCLONE_TEST_LIBS_server_test diffclone_server_core diffclone_loadgen_core PkgConfig::HTTPLIB)
set(DIFFCLONE_TEST_LIBS_baselines_server_test diffclone_server_core)
set(DIFFCLONE_TEST_LIBS_policy_client_test diffclone_client_lib diffclone_server_core)
set(DIFFCLONE_TEST_LIBS_dataset_test diffclone_dataset)
set(DIFFCLONE_TEST_LIBS_chunk_executor_test diffclone_client_lib)
set(DIFFCLONE_TEST_LIBS_camera_test diffclone_camera)
set(DIFFCLONE_TEST_LIBS_tls_test diffclone_client_lib diffclone_server_core)
set(DIFFCLONE_TEST_LIBS_auth_test diffclone_client_lib diffclone_server_core)
set(DIFFCLONE_TEST_LIBS_discovery_test diffclone_server_core diffclone_client_lib)
set(DIFFCLONE_TEST_LIBS_robot_test diffclone_robot_core diffclone_sim_bridge diffclone_server_core)

# One executable per tests/*_test.cc. Tests that need fixtures read DIFFCLONE_TESTDATA.
file(GLOB DIFFCLONE_TEST_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/*_test.cc)
foreach(src ${DIFFCLONE_TEST_SOURCES})
  get_filename_component(name ${src} NAME_WE)
  add_executable(${name} ${src} test_util.cc)
  target_link_libraries(${name} PRIVATE diffclone_model ${DIFFCLONE_TEST_LIBS_${name}} GTest::gtest
                        GTest::gtest_main GTest::gmock ZLIB::ZLIB)
  target_compile_definitions(${name} PRIVATE
    DIFFCLONE_TESTDATA="${DIFFCLONE_TESTDATA}"
    DIFFCLONE_SOURCE_DIR="${PROJECT_SOURCE_DIR}"
    DIFFCLONE_BINARY_DIR="${CMAKE_BINARY_DIR}")
  add_test(NAME ${name} COMMAND ${name})
  set_tests_properties(${name} PROPERTIES FIXTURES_REQUIRED "fixtures_tiny;fixtures_full"
                       TIMEOUT 1800)
endforeach()

# Tests that run the programs themselves.
add_dependencies(server_test diffclone_infer diffclone_server)
add_dependencies(auth_test diffclone_server)
add_dependencies(tls_test diffclone_loadgen)
add_dependencies(sim_eval_test diffclone_sim)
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

# The deployment files (docs/deploy.md). The Kubernetes manifests, deploy/compose.yaml and the
# Dockerfile against the programs' real flags (ports, probes, grace period, selectors):
add_test(NAME deploy_manifests_test
         COMMAND ${DIFFCLONE_PYTHON} ${CMAKE_CURRENT_SOURCE_DIR}/deploy/manifests_test.py
                 ${PROJECT_SOURCE_DIR} ${CMAKE_BINARY_DIR})
set_tests_properties(deploy_manifests_test PROPERTIES LABELS "python;deploy" TIMEOUT 120)
# The image's build steps without a Docker engine: deploy/docker/stage.sh into a scratch prefix
# (a no-op build of this folder when it is up to date), the staged server run as the image's
# ENTRYPOINT/CMD and probed with its HEALTHCHECK, the compose eval job, and every library from
# deploy/docker/runtime-packages.txt. The image is a plain Release build, so only here.
if(CMAKE_BUILD_TYPE STREQUAL "Release" AND NOT DIFFCLONE_SANITIZE)
  add_test(NAME image_test
           COMMAND ${DIFFCLONE_PYTHON} ${CMAKE_CURRENT_SOURCE_DIR}/deploy/image_test.py
                   ${PROJECT_SOURCE_DIR} ${CMAKE_BINARY_DIR})
  set_tests_properties(image_test PROPERTIES LABELS "deploy" TIMEOUT 600)
endif()

# Recorded demonstration datasets (the simulation's directories, TOTO's pickles), for
# `diffclone_robot replay`. Only abseil, nlohmann_json and the standard library: no OpenCV (the
# caller opens the frames) and nothing from model/ (the client does not link the model).
add_library(diffclone_dataset STATIC
  array.cc
  dataset.cc
  npy_reader.cc
  pickle_convert.cc
  pickle_globals.cc
  pickle_opcodes.cc
  pickle_reader.cc
  pickle_value.cc
  read_file.cc
  sim_dataset.cc
  toto_dataset.cc)
target_include_directories(diffclone_dataset PUBLIC ${PROJECT_SOURCE_DIR})
target_link_libraries(diffclone_dataset
  PUBLIC absl::status absl::statusor absl::strings
  PRIVATE diffclone_common absl::str_format nlohmann_json::nlohmann_json)

# Recorded demonstration datasets in the simulation's layout, for `diffclone_robot replay`.
# TOTO's pickles are converted to it in Python (model/python/train/toto_to_sim.py), where a
# restricted unpickler reads them; nothing here parses a pickle. Only abseil, nlohmann_json,
# common/ (files, .npy) and the standard library: no OpenCV (the caller opens the frames) and
# nothing from model/ (the client does not link the model).
add_library(diffclone_dataset STATIC dataset.cc sim_dataset.cc)
target_include_directories(diffclone_dataset PUBLIC ${PROJECT_SOURCE_DIR})
target_link_libraries(diffclone_dataset
  PUBLIC absl::status absl::statusor absl::strings
  PRIVATE diffclone_common absl::str_format nlohmann_json::nlohmann_json)

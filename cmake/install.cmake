# What the container image holds (deploy/docker/stage.sh installs it, the Dockerfile copies it):
#   bin/                        the server, the command-line client, the simulation, the robot
#                               client and the load generator
#   share/diffclone/models/     the default model, models/pour.bin
#   share/diffclone/sim/        the simulation's scene (diffclone_sim --scene, since the
#                               compiled-in default points into the source tree)
# `cmake --build BUILD --target diffclone_image` builds exactly the installed programs;
# `cmake --install BUILD --component diffclone --prefix PREFIX` installs them.
set(DIFFCLONE_IMAGE_PROGRAMS diffclone_server diffclone_client diffclone_sim diffclone_robot
    diffclone_loadgen)
add_custom_target(diffclone_image)
add_dependencies(diffclone_image ${DIFFCLONE_IMAGE_PROGRAMS})
install(TARGETS ${DIFFCLONE_IMAGE_PROGRAMS} RUNTIME DESTINATION bin COMPONENT diffclone)
install(FILES ${PROJECT_SOURCE_DIR}/models/pour.bin DESTINATION share/diffclone/models
        COMPONENT diffclone)
install(FILES ${PROJECT_SOURCE_DIR}/sim_client/assets/pour.xml DESTINATION share/diffclone/sim
        COMPONENT diffclone)

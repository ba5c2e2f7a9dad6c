# What the container images hold (deploy/docker/stage.sh installs it, the Dockerfile copies it).
# One install component per image, so that the server's image carries none of the
# simulation's run-time (MuJoCo, Mesa's renderers, OpenCV's video I/O), and the default model:
#   server   bin/: the server, the command-line client (the HEALTHCHECK and the exec probes
#            run it) and the load generator
#   models   pour.bin: the default model, which the server image holds once, in /models
#   sim      bin/: the simulation and the robot client; share/diffclone/sim/: the scene
#            (diffclone_sim --scene, since the compiled-in default points into the source tree)
# `cmake --build BUILD --target diffclone_image` builds exactly the installed programs;
# `cmake --install BUILD --component server --prefix PREFIX` installs one image's part.
set(DIFFCLONE_IMAGE_SERVER_PROGRAMS diffclone_server diffclone_client diffclone_loadgen)
set(DIFFCLONE_IMAGE_SIM_PROGRAMS diffclone_sim diffclone_robot)
add_custom_target(diffclone_image)
add_dependencies(diffclone_image ${DIFFCLONE_IMAGE_SERVER_PROGRAMS}
                 ${DIFFCLONE_IMAGE_SIM_PROGRAMS})
install(TARGETS ${DIFFCLONE_IMAGE_SERVER_PROGRAMS} RUNTIME DESTINATION bin COMPONENT server)
install(FILES ${PROJECT_SOURCE_DIR}/models/pour.bin DESTINATION . COMPONENT models)
install(TARGETS ${DIFFCLONE_IMAGE_SIM_PROGRAMS} RUNTIME DESTINATION bin COMPONENT sim)
install(FILES ${PROJECT_SOURCE_DIR}/sim_client/assets/pour.xml DESTINATION share/diffclone/sim
        COMPONENT sim)

# The API: C++ messages and gRPC stubs generated from the .proto files here, in one library
# that the server and every client link.
set(_gen ${CMAKE_CURRENT_BINARY_DIR})
set(_outputs)
foreach(proto diffclone/v1/policy diffclone/v1/robot_bridge grpc/health/v1/health)
  set(_src ${CMAKE_CURRENT_SOURCE_DIR}/${proto}.proto)
  set(_out ${_gen}/${proto}.pb.cc ${_gen}/${proto}.pb.h ${_gen}/${proto}.grpc.pb.cc
           ${_gen}/${proto}.grpc.pb.h)
  add_custom_command(
    OUTPUT ${_out}
    COMMAND protobuf::protoc
    ARGS --proto_path=${CMAKE_CURRENT_SOURCE_DIR} --cpp_out=${_gen} --grpc_out=${_gen}
         --plugin=protoc-gen-grpc=$<TARGET_FILE:gRPC::grpc_cpp_plugin> ${_src}
    DEPENDS ${_src} protobuf::protoc gRPC::grpc_cpp_plugin
    COMMENT "protoc: ${proto}.proto")
  list(APPEND _outputs ${_out})
endforeach()
add_library(diffclone_proto STATIC ${_outputs})
# Generated code is not ours to keep warning-free.
target_compile_options(diffclone_proto PRIVATE -w)
target_include_directories(diffclone_proto SYSTEM PUBLIC ${_gen})
target_link_libraries(diffclone_proto PUBLIC gRPC::grpc++ protobuf::libprotobuf)

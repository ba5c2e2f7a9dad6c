# buf (npm package @bufbuild/buf, pinned in proto/check.sh) for the API's protos: `buf lint` and
# `buf breaking`, run by proto/check.sh (CI runs it as the ctest proto_check). docs/api.md says
# what the two guard.
version: v2
# FILE: a change that breaks generated code (a rename, a moved field) breaks the build of a
# robot's client as surely as a wire change breaks the robot, so both count.
breaking:
  use:
    - FILE
# New services, RPCs and messages follow buf's STANDARD rules; the names diffclone.v1 had before
# are kept with per-line `buf:lint:ignore` comments. grpc/health is gRPC's own file, vendored.
lint:
  use:
    - STANDARD
  ignore:
    - grpc

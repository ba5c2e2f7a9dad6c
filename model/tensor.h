// Small dense float types shared by the layers. Activations are row-major float buffers;
// Eigen maps give the maths without copies.
#ifndef DIFFCLONE_MODEL_TENSOR_H_
#define DIFFCLONE_MODEL_TENSOR_H_

#include <cstdint>
#include <string>
#include <vector>

#include <Eigen/Core>

namespace diffclone {

using MatrixRM = Eigen::Matrix<float, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;
using MatrixMapRM = Eigen::Map<MatrixRM>;
using ConstMatrixMapRM = Eigen::Map<const MatrixRM>;
using VectorMap = Eigen::Map<Eigen::VectorXf>;
using ConstVectorMap = Eigen::Map<const Eigen::VectorXf>;

using Shape = std::vector<int64_t>;

int64_t NumElements(const Shape& shape);
// "[256, 7, 5]": the form error messages use.
std::string ShapeString(const Shape& shape);

// A read-only view of float weights. The memory belongs to a WeightsFile, which outlives
// every model built from it.
struct TensorRef {
  const float* data = nullptr;
  Shape shape;
  int64_t numel() const { return NumElements(shape); }
  ConstMatrixMapRM matrix(int64_t rows, int64_t cols) const {
    return ConstMatrixMapRM(data, rows, cols);
  }
  ConstVectorMap vector() const { return ConstVectorMap(data, numel()); }
};

}  // namespace diffclone

#endif  // DIFFCLONE_MODEL_TENSOR_H_

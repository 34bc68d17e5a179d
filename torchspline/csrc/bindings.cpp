// Direct Python bindings of the operators' CPU kernels (a file of its own: torch/extension.h and
// pybind11 are slow to compile, and beside ops.cpp they build in parallel).
#include <torch/extension.h>

#include <string>
#include <vector>

#include "common.h"

// The Python module torchspline._native_ops: importing it loads the library, whose operators
// (ops.cpp, knot_ops.cpp, normal_equations.cpp) register with torch. Its functions are the
// operators' CPU kernels bound directly (no dispatcher): the eager native path calls
// them (torchspline/splines/_native.py), since a call through torch.ops costs ~5 µs of argument
// parsing and boxed dispatch, which small calls feel; traced code (torch.compile) and every other
// caller use torch.ops.torchspline, with its Autograd refusal and fake kernels. The direct
// functions record nothing for autograd: the library calls them only where autograd is not
// recording through them (inside its Functions, under no_grad, on detached tensors).
namespace {
// The direct binding of an operator's CPU kernel `fn`, recorded by torch.profiler under the
// operator's name as a call through the dispatcher is (the learning-step benchmark counts them).
template <typename R, typename... A>
void bind(pybind11::module_& m, const char* name, R (*fn)(A...)) {
  const std::string recorded = std::string("torchspline::") + name;
  m.def(name, [fn, recorded](A... args) -> R {
    RECORD_FUNCTION(recorded, std::vector<c10::IValue>());
    return fn(args...);
  });
}
}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  using namespace torchspline::native;
  m.doc() = "torchspline native CPU kernels (torch.ops.torchspline), and the same kernels bound directly";
  bind(m, "lie_forward", &lie_forward);
  bind(m, "lie_backward", &lie_backward);
  bind(m, "rd_forward", &rd_forward);
  bind(m, "rd_backward", &rd_backward);
  bind(m, "locate", &locate);
  bind(m, "lie_retract", &lie_retract);
  bind(m, "lie_retract_backward", &lie_retract_backward);
  bind(m, "lie_differences", &lie_differences);
  bind(m, "lie_check", &lie_check);
}

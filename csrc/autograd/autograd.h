// What the autograd kernels of csrc/autograd/<op>.cpp share (docs/design.md §11, "Autograd").
//
// Every op's autograd is a C++ kernel on the Autograd dispatch key (a Python registration costs
// about 0.5 ms of host time per forward + backward, more than the CUDA kernels take). A
// differentiable op is a torch::autograd::Function that calls the op below autograd in its
// forward and the backward op in its backward, both through the dispatcher, so one kernel serves
// every backend (and fake tensors). An op without a gradient registers `not_differentiable`,
// a backward op without a double backward `no_double_backward`.
#pragma once

#include <torch/autograd.h>
#include <torch/library.h>

#include <string>
#include <utility>

namespace livip3d::autograd {

using torch::autograd::AutogradContext;
using torch::autograd::variable_list;

// The typed handle of livip3d::<name> (e.g. "bev_sample"); look it up once (a static local).
template <class Signature>
c10::TypedOperatorHandle<Signature> typed_op(const char* name) {
  return c10::Dispatcher::singleton().findSchemaOrThrow((std::string("livip3d::") + name).c_str(), "")
      .template typed<Signature>();
}

// Runs `call` (an op call through the dispatcher) from a backward. Recording a graph of the
// backward (create_graph=True), the call goes through the op's own Autograd kernel: its double
// backward, or its refusal with a clear message. Otherwise below autograd, at no autograd cost.
template <class Call>
auto call_in_backward(Call&& call) {
  if (torch::autograd::GradMode::is_enabled()) {
    return call();
  }
  at::AutoDispatchBelowADInplaceOrView below;
  return call();
}

// The gradient of an output that the graph did not use (undefined): zeros like the output.
inline at::Tensor or_zeros(const at::Tensor& grad, const at::Tensor& like) {
  return grad.defined() ? grad : at::zeros_like(like);
}

// An Autograd kernel for an op without a gradient: it runs the op below autograd and, where an
// input requires grad, gives the floating outputs a backward that raises
// "livip3d.ops.<op> is not differentiable; <hint>" (never a silently dropped gradient).
torch::CppFunction not_differentiable(std::string op, std::string hint);

// not_differentiable for the backward op of <op>: "livip3d.ops.<op>'s backward is not
// differentiable; double backward is not implemented".
inline torch::CppFunction no_double_backward(const std::string& op) {
  return not_differentiable(op + "'s backward", "double backward is not implemented");
}

}  // namespace livip3d::autograd

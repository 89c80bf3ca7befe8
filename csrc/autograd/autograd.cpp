// The shared parts of csrc/autograd/: the Autograd kernel of the ops without a gradient.
#include "autograd.h"

#include <ATen/core/stack.h>

#include <functional>
#include <memory>
#include <vector>

namespace livip3d::autograd {

namespace {

// The node of the outputs of a not-differentiable op: its backward raises.
class Refusal : public torch::autograd::Function<Refusal> {
 public:
  // inputs: the op's tensor arguments (what may require grad); run: the op below autograd, its
  // tensor outputs in one list.
  static variable_list forward(AutogradContext* ctx, at::TensorList inputs, const std::string& message,
                               const std::function<variable_list()>& run) {
    ctx->saved_data["message"] = message;
    return run();
  }

  static variable_list backward(AutogradContext* ctx, variable_list /*grads*/) {
    TORCH_CHECK(false, ctx->saved_data["message"].toStringRef());
    return {};
  }
};

// A boxed kernel, so that one class serves every schema: the op's tensor arguments are read off
// the stack, its outputs (tensors and tensor lists) go back onto it.
class NotDifferentiableKernel final : public c10::OperatorKernel {
 public:
  explicit NotDifferentiableKernel(std::string message) : message_(std::move(message)) {}

  void operator()(const c10::OperatorHandle& op, c10::DispatchKeySet keys, torch::jit::Stack* stack) {
    const size_t num_arguments = op.schema().arguments().size();
    const size_t num_returns = op.schema().returns().size();
    std::vector<at::Tensor> inputs;
    for (const c10::IValue& argument : torch::jit::last(*stack, num_arguments)) {
      if (argument.isTensor()) {
        inputs.push_back(argument.toTensor());
      } else if (argument.isTensorList()) {
        for (const at::Tensor& t : argument.toTensorVector()) inputs.push_back(t);
      }
    }
    bool any_requires_grad = false;
    for (const at::Tensor& t : inputs) any_requires_grad = any_requires_grad || (t.defined() && t.requires_grad());
    const auto run_below_autograd = [&] {
      at::AutoDispatchBelowADInplaceOrView below;
      op.redispatchBoxed(keys & c10::after_autograd_keyset, stack);
    };
    if (!(torch::autograd::GradMode::is_enabled() && any_requires_grad)) {
      run_below_autograd();  // nothing to differentiate: no node at all
      return;
    }
    std::vector<int64_t> list_sizes(num_returns, -1);  // -1: a Tensor; n: a Tensor[] of n
    const auto run = [&]() -> variable_list {
      run_below_autograd();
      variable_list outputs;
      size_t i = 0;
      for (const c10::IValue& returned : torch::jit::last(*stack, num_returns)) {
        if (returned.isTensorList()) {
          const std::vector<at::Tensor> list = returned.toTensorVector();
          list_sizes[i] = static_cast<int64_t>(list.size());
          outputs.insert(outputs.end(), list.begin(), list.end());
        } else {
          TORCH_INTERNAL_ASSERT(returned.isTensor(), op.schema().name(), ": not_differentiable handles Tensor and "
                                "Tensor[] returns only");
          outputs.push_back(returned.toTensor());
        }
        ++i;
      }
      torch::jit::drop(*stack, num_returns);
      return outputs;
    };
    const variable_list outputs = Refusal::apply(at::TensorList(inputs), message_, run);
    auto next = outputs.begin();
    for (const int64_t size : list_sizes) {
      if (size < 0) {
        torch::jit::push(*stack, *next++);
      } else {
        torch::jit::push(*stack, std::vector<at::Tensor>(next, next + size));
        next += size;
      }
    }
  }

 private:
  std::string message_;
};

}  // namespace

torch::CppFunction not_differentiable(std::string op, std::string hint) {
  return torch::CppFunction::makeFromBoxedFunctor(
      std::make_unique<NotDifferentiableKernel>("livip3d.ops." + op + " is not differentiable; " + hint));
}

}  // namespace livip3d::autograd

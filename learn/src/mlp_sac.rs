//! SAC's update written out for MLP networks on the CPU: the equations of [`crate::sac`], their
//! forward and backward passes derived by hand, each matrix product one libtorch `mm` over
//! slices in place (its BLAS, its threads) and the elementwise work of each layer fused into
//! one loop. libtorch's autograd dispatches a few hundred small operations an update, each
//! with its allocation and thread-pool wake-up; here an update costs its matrix products and
//! little else.
//!
//! The networks stay libtorch's: this module reads their flat parameter buffers (the
//! optimisers' and the targets'), hands the Adam optimisers flat gradients in the same layout,
//! and leaves the Polyak step and α to [`crate::learner::Networks`]. It applies where every
//! network is an MLP over floats on the CPU ([`MlpSac::new`] says where it does not).

use std::collections::HashMap;
use std::ops::Range;

use policy::{LOG_STD_MAX, LOG_STD_MIN};
use rand_chacha::ChaCha8Rng;
use tch::{Device, Kind, Tensor};

use super::learner::{Networks, UpdateReport};
use super::memory::Batch;
use super::model::QCritic;
use super::phases::PhaseClock;
use crate::config::{Architecture, LearnerConfig};

/// One dense layer y = x·Wᵀ + b, W `[outputs, inputs]` row-major, as offsets into a flat
/// parameter buffer (and into its gradient, laid out alike).
#[derive(Clone, Debug)]
struct Dense {
    weight: usize,
    bias: usize,
    inputs: usize,
    outputs: usize,
}

/// A row-major matrix operand for [`product`], its transposition given by the strides.
#[derive(Clone, Copy)]
struct Operand<'a> {
    data: &'a [f32],
    row_stride: usize,
    column_stride: usize,
}

impl<'a> Operand<'a> {
    /// `data` as a `rows × columns` matrix, row-major with a row stride of `width`.
    fn rows(data: &'a [f32], width: usize) -> Self {
        Self {
            data,
            row_stride: width,
            column_stride: 1,
        }
    }

    /// The transpose of `data` read row-major with a row stride of `width`.
    fn transposed(data: &'a [f32], width: usize) -> Self {
        Self {
            data,
            row_stride: 1,
            column_stride: width,
        }
    }

    fn last_index(&self, rows: usize, columns: usize) -> usize {
        (rows - 1) * self.row_stride + (columns - 1) * self.column_stride
    }
}

/// `data` seen by libtorch as a `[rows, columns]` tensor with the given strides, in place.
///
/// SAFETY: the caller keeps `data` alive, and its `rows × columns` elements inside it, while
/// the tensor is used.
unsafe fn tensor_view(data: *const f32, shape: (usize, usize), strides: (usize, usize)) -> Tensor {
    let size = [shape.0 as i64, shape.1 as i64];
    let strides = [strides.0 as i64, strides.1 as i64];
    // SAFETY: as the caller promises.
    unsafe { Tensor::from_blob(data.cast(), &size, &strides, Kind::Float, Device::Cpu) }
}

/// dst `[m, n]` (row-major, dense) = lhs `[m, k]` · rhs `[k, n]`, added to dst's values when
/// `accumulate`: one libtorch matrix product over the slices in place, on its BLAS and its
/// threads.
fn product(
    dst: &mut [f32],
    (m, n, k): (usize, usize, usize),
    lhs: Operand,
    rhs: Operand,
    accumulate: bool,
) {
    assert!(dst.len() >= m * n, "the product's destination holds m × n");
    assert!(lhs.last_index(m, k) < lhs.data.len() && rhs.last_index(k, n) < rhs.data.len());
    let operand = |o: &Operand, shape| {
        // SAFETY: the operand's elements lie inside its slice (asserted above), borrowed for
        // the whole product.
        unsafe { tensor_view(o.data.as_ptr(), shape, (o.row_stride, o.column_stride)) }
    };
    let (lhs, rhs) = (operand(&lhs, (m, k)), operand(&rhs, (k, n)));
    // SAFETY: dst holds m × n elements (asserted above) and is borrowed mutably throughout, so
    // it overlaps neither operand.
    let mut out = unsafe { tensor_view(dst.as_mut_ptr(), (m, n), (n, 1)) };
    if accumulate {
        let _ = out.addmm_(&lhs, &rhs);
    } else {
        let _ = lhs.mm_out(&out, &rhs);
    }
}

impl Dense {
    fn new(offsets: &HashMap<String, usize>, name: &str, inputs: usize, outputs: usize) -> Self {
        let offset = |part: &str| {
            *offsets
                .get(&format!("{name}.{part}"))
                .unwrap_or_else(|| panic!("{name}.{part} is an optimised variable"))
        };
        Self {
            weight: offset("weight"),
            bias: offset("bias"),
            inputs,
            outputs,
        }
    }

    fn weight<'a>(&self, parameters: &'a [f32]) -> &'a [f32] {
        &parameters[self.weight..self.weight + self.inputs * self.outputs]
    }

    /// y = f(x·Wᵀ + b) for `rows` rows of x: the product, then the bias and the activation f
    /// in one pass over y.
    fn forward(
        &self,
        parameters: &[f32],
        x: &[f32],
        rows: usize,
        y: &mut Vec<f32>,
        activation: impl Fn(f32) -> f32,
    ) {
        y.resize(rows * self.outputs, 0.0);
        let weight = Operand::transposed(self.weight(parameters), self.inputs);
        let x_rows = Operand::rows(x, self.inputs);
        product(y, (rows, self.outputs, self.inputs), x_rows, weight, false);
        let bias = &parameters[self.bias..self.bias + self.outputs];
        for row in y.chunks_exact_mut(self.outputs) {
            for (value, b) in row.iter_mut().zip(bias) {
                *value = activation(*value + b);
            }
        }
    }

    /// ∂W = gᵀ·x and ∂b = Σ_rows g, for g = ∂loss/∂y, written into `gradient`.
    fn parameter_gradients(&self, x: &[f32], g: &[f32], rows: usize, gradient: &mut [f32]) {
        let (weight, bias) = (
            self.weight..self.weight + self.inputs * self.outputs,
            self.bias,
        );
        let g_transposed = Operand::transposed(g, self.outputs);
        let x = Operand::rows(x, self.inputs);
        let shape = (self.outputs, self.inputs, rows);
        product(&mut gradient[weight], shape, g_transposed, x, false);
        let bias = &mut gradient[bias..bias + self.outputs];
        bias.fill(0.0);
        for row in g.chunks_exact(self.outputs) {
            for (sum, value) in bias.iter_mut().zip(row) {
                *sum += value;
            }
        }
    }

    /// ∂x = g·W, for the input columns `columns` alone.
    fn input_gradient(
        &self,
        parameters: &[f32],
        g: &[f32],
        rows: usize,
        columns: Range<usize>,
        dx: &mut Vec<f32>,
    ) {
        let width = columns.len();
        dx.resize(rows * width, 0.0);
        let weight = &self.weight(parameters)[columns.start..];
        let weight = Operand::rows(weight, self.inputs);
        let g = Operand::rows(g, self.outputs);
        product(dx, (rows, width, self.outputs), g, weight, false);
    }
}

/// Hidden layers, each followed by a ReLU.
#[derive(Clone, Debug)]
struct Hidden {
    layers: Vec<Dense>,
}

impl Hidden {
    fn new(offsets: &HashMap<String, usize>, prefix: &str, input: usize, widths: &[i64]) -> Self {
        let mut width = input;
        let layers = widths
            .iter()
            .enumerate()
            .map(|(k, &size)| {
                let layer = Dense::new(
                    offsets,
                    &format!("{prefix}.hidden{k}"),
                    width,
                    size as usize,
                );
                width = size as usize;
                layer
            })
            .collect();
        Self { layers }
    }

    fn width(&self) -> usize {
        self.layers
            .last()
            .expect("at least one hidden layer")
            .outputs
    }

    /// hₗ = ReLU(hₗ₋₁·Wₗᵀ + bₗ), h₀ = x; `outputs[l]` = hₗ₊₁.
    fn forward(&self, parameters: &[f32], x: &[f32], rows: usize, outputs: &mut Vec<Vec<f32>>) {
        outputs.resize_with(self.layers.len(), Vec::new);
        for (l, layer) in self.layers.iter().enumerate() {
            let (before, after) = outputs.split_at_mut(l);
            let input = before.last().map_or(x, Vec::as_slice);
            layer.forward(parameters, input, rows, &mut after[0], |v| v.max(0.0));
        }
    }

    /// Back from g = ∂loss/∂(last output) in `scratch.g`, overwritten, through the `outputs`
    /// of the forward pass from `x`: the parameters' gradients into `gradient` when there is
    /// one, and ∂loss/∂x for the columns of `input` into its buffer when asked.
    #[allow(clippy::too_many_arguments)]
    fn backward(
        &self,
        parameters: &[f32],
        x: &[f32],
        outputs: &[Vec<f32>],
        scratch: &mut Scratch,
        rows: usize,
        mut gradient: Option<&mut [f32]>,
        input: Option<(Range<usize>, &mut Vec<f32>)>,
    ) {
        let Scratch { g, below, .. } = scratch;
        for (l, layer) in self.layers.iter().enumerate().rev() {
            // ReLU′: the gradient passes where the output is positive (a select, not a
            // branch: half the outputs are 0, and a branch would mispredict on each).
            for (g, &h) in g.iter_mut().zip(&outputs[l]) {
                *g = if h > 0.0 { *g } else { 0.0 };
            }
            let layer_input = if l == 0 { x } else { &outputs[l - 1] };
            if let Some(gradient) = gradient.as_deref_mut() {
                layer.parameter_gradients(layer_input, g, rows, gradient);
            }
            if l > 0 {
                layer.input_gradient(parameters, g, rows, 0..layer.inputs, below);
                std::mem::swap(g, below);
            } else if let Some((columns, dx)) = input {
                layer.input_gradient(parameters, g, rows, columns, dx);
                return;
            }
        }
    }
}

/// ∂loss/∂h for a head y = h·Wᵀ + b given ∂loss/∂y: g·W, summed over the heads given, into
/// `sum`.
fn heads_input_gradient(
    parameters: &[f32],
    heads: &[(&Dense, &[f32])],
    rows: usize,
    sum: &mut Vec<f32>,
) {
    let width = heads[0].0.inputs;
    sum.resize(rows * width, 0.0);
    for (k, (head, g)) in heads.iter().enumerate() {
        let weight = Operand::rows(head.weight(parameters), head.inputs);
        let g = Operand::rows(g, head.outputs);
        product(sum, (rows, width, head.outputs), g, weight, k > 0);
    }
}

/// The buffers a backward pass works in, kept from one update to the next.
#[derive(Default)]
struct Scratch {
    /// ∂loss/∂(a layer's output), then its input.
    g: Vec<f32>,
    below: Vec<f32>,
    /// The actor's ∂J/∂μ and ∂J/∂log σ.
    d_mean: Vec<f32>,
    d_log_std: Vec<f32>,
}

/// A critic Q(s, a): hidden layers over [s, a] and one output, its offsets counted from the
/// start of its own parameters.
#[derive(Clone, Debug)]
struct Critic {
    hidden: Hidden,
    out: Dense,
    /// Its parameters in the critic optimiser's flat buffer (and the targets', laid out alike).
    range: Range<usize>,
    state_width: usize,
}

/// One critic's forward pass over a batch: its input [s, a], hidden outputs and Q.
#[derive(Default)]
struct CriticPass {
    input: Vec<f32>,
    outputs: Vec<Vec<f32>>,
    q: Vec<f32>,
}

impl Critic {
    /// Q(s, a) for the rows of `states` and `actions`, from this critic's own `parameters`,
    /// into `pass`.
    fn forward(
        &self,
        parameters: &[f32],
        (states, actions): (&[f32], &[f32]),
        rows: usize,
        pass: &mut CriticPass,
    ) {
        pass.input.clear();
        let action_width = actions.len() / rows;
        let pairs = states
            .chunks_exact(self.state_width)
            .zip(actions.chunks_exact(action_width));
        for (state, action) in pairs {
            pass.input.extend_from_slice(state);
            pass.input.extend_from_slice(action);
        }
        self.hidden
            .forward(parameters, &pass.input, rows, &mut pass.outputs);
        let features = pass.outputs.last().expect("at least one hidden layer");
        self.out
            .forward(parameters, features, rows, &mut pass.q, |v| v);
    }

    /// Back from ∂loss/∂Q: the parameters' gradients into `gradient`, or ∂loss/∂a into `da`.
    #[allow(clippy::too_many_arguments)]
    fn backward(
        &self,
        parameters: &[f32],
        pass: &CriticPass,
        dq: &[f32],
        rows: usize,
        scratch: &mut Scratch,
        mut gradient: Option<&mut [f32]>,
        da: Option<&mut Vec<f32>>,
    ) {
        let features = pass.outputs.last().expect("at least one hidden layer");
        if let Some(gradient) = gradient.as_deref_mut() {
            self.out.parameter_gradients(features, dq, rows, gradient);
        }
        heads_input_gradient(parameters, &[(&self.out, dq)], rows, &mut scratch.g);
        let inputs = self.hidden.layers[0].inputs;
        let action_columns = da.map(|da| (self.state_width..inputs, da));
        self.hidden.backward(
            parameters,
            &pass.input,
            &pass.outputs,
            scratch,
            rows,
            gradient,
            action_columns,
        );
    }
}

/// π(a|s) = tanh of a Gaussian: hidden layers, then heads μ and log σ.
#[derive(Clone, Debug)]
struct Actor {
    hidden: Hidden,
    mean: Dense,
    log_std: Dense,
}

/// One actor pass: the hidden outputs, the heads, the noise ε drawn, a = tanh(μ + σε) and
/// log π(a|s) per row.
#[derive(Default)]
struct ActorPass {
    outputs: Vec<Vec<f32>>,
    mean: Vec<f32>,
    /// log σ before the clamp.
    raw_log_std: Vec<f32>,
    noise: Vec<f32>,
    action: Vec<f32>,
    log_prob: Vec<f32>,
}

/// softplus(x) = ln(1 + eˣ), linear above 20 as libtorch's.
fn softplus(x: f32) -> f32 {
    if x > 20.0 { x } else { x.exp().ln_1p() }
}

impl Actor {
    /// a = tanh(u), u = μ + σε, and log π(a|s) = Σ [log N(u; μ, σ) − log(1 − tanh²u)] with
    /// log(1 − tanh²u) = 2(log 2 − u − softplus(−2u))   (SAC, eq. 21; as `model::Actor::sample`)
    /// The pass goes into `pass`, whose `noise` holds ε.
    fn sample(&self, parameters: &[f32], states: &[f32], rows: usize, pass: &mut ActorPass) {
        self.hidden
            .forward(parameters, states, rows, &mut pass.outputs);
        let features = pass.outputs.last().expect("at least one hidden layer");
        self.mean
            .forward(parameters, features, rows, &mut pass.mean, |v| v);
        self.log_std
            .forward(parameters, features, rows, &mut pass.raw_log_std, |v| v);
        let width = self.mean.outputs;
        let half_log_two_pi = 0.5 * (2.0 * std::f32::consts::PI).ln();
        pass.action.clear();
        pass.log_prob.clear();
        pass.log_prob.resize(rows, 0.0);
        let heads = pass.mean.iter().zip(&pass.raw_log_std).zip(&pass.noise);
        for (i, ((&mu, &raw), &epsilon)) in heads.enumerate() {
            let log_std = raw.clamp(LOG_STD_MIN, LOG_STD_MAX);
            let u = mu + log_std.exp() * epsilon;
            let gaussian = -0.5 * epsilon * epsilon - log_std - half_log_two_pi;
            let squash = 2.0 * (std::f32::consts::LN_2 - u - softplus(-2.0 * u));
            pass.log_prob[i / width] += gaussian - squash;
            pass.action.push(u.tanh());
        }
    }

    /// ∂J_π/∂θ into `gradient` for J_π = (1/B) Σ_b [α log π(ã_b|s_b) − q_b], given ∂q_b/∂ã_b:
    /// ∂J/∂u = (α · 2 tanh u − ∂q/∂ã · (1 − tanh²u)) / B (∂ log π/∂u = 2 tanh u, the
    /// squash correction's), ∂J/∂μ = ∂J/∂u, ∂J/∂log σ = ∂J/∂u · σε − α/B inside the clamp.
    #[allow(clippy::too_many_arguments)]
    fn backward(
        &self,
        parameters: &[f32],
        states: &[f32],
        pass: &ActorPass,
        alpha: f32,
        dq_da: &[f32],
        rows: usize,
        scratch: &mut Scratch,
        gradient: &mut [f32],
    ) {
        let scale = 1.0 / rows as f32;
        let Scratch {
            g,
            d_mean,
            d_log_std,
            ..
        } = &mut *scratch;
        d_mean.clear();
        d_log_std.clear();
        let steps = pass.action.iter().zip(&pass.raw_log_std).zip(&pass.noise);
        for (((&a, &raw), &epsilon), &dq) in steps.zip(dq_da) {
            let du = scale * (alpha * 2.0 * a - dq * (1.0 - a * a));
            d_mean.push(du);
            d_log_std.push(if (LOG_STD_MIN..=LOG_STD_MAX).contains(&raw) {
                du * raw.exp() * epsilon - scale * alpha
            } else {
                0.0
            });
        }
        let features = pass.outputs.last().expect("at least one hidden layer");
        self.mean
            .parameter_gradients(features, d_mean, rows, gradient);
        self.log_std
            .parameter_gradients(features, d_log_std, rows, gradient);
        let heads = [(&self.mean, &d_mean[..]), (&self.log_std, &d_log_std[..])];
        heads_input_gradient(parameters, &heads, rows, g);
        self.hidden.backward(
            parameters,
            states,
            &pass.outputs,
            scratch,
            rows,
            Some(gradient),
            None,
        );
    }
}

/// A CPU float tensor's values, borrowed.
fn floats(tensor: &Tensor) -> &[f32] {
    assert!(
        tensor.device() == Device::Cpu && tensor.kind() == Kind::Float && tensor.is_contiguous(),
        "a contiguous float tensor on the CPU"
    );
    // SAFETY: the tensor's storage holds numel contiguous floats (asserted above), alive while
    // the tensor is borrowed.
    unsafe { std::slice::from_raw_parts(tensor.data_ptr() as *const f32, tensor.numel()) }
}

/// A CPU float tensor's values, to be written.
fn floats_mut(tensor: &mut Tensor) -> &mut [f32] {
    let length = floats(tensor).len();
    // SAFETY: as in `floats`, and the tensor is borrowed mutably.
    unsafe { std::slice::from_raw_parts_mut(tensor.data_ptr() as *mut f32, length) }
}

/// `length` zeros in a CPU float tensor: a flat gradient, written through [`floats_mut`] and
/// handed to an optimiser without a copy.
fn zeros(length: usize) -> Tensor {
    Tensor::zeros([length as i64], (Kind::Float, Device::Cpu))
}

/// Disjoint mutable slices of `buffer`, one for each of `ranges` (which must not overlap).
fn split_ranges<'a>(buffer: &'a mut [f32], ranges: &[Range<usize>]) -> Vec<&'a mut [f32]> {
    let mut order: Vec<usize> = (0..ranges.len()).collect();
    order.sort_by_key(|&i| ranges[i].start);
    let mut slices: Vec<Option<&mut [f32]>> = (0..ranges.len()).map(|_| None).collect();
    let (mut rest, mut consumed) = (buffer, 0);
    for i in order {
        let range = &ranges[i];
        let (_, tail) = rest.split_at_mut(range.start - consumed);
        let (slice, tail) = tail.split_at_mut(range.len());
        slices[i] = Some(slice);
        (rest, consumed) = (tail, range.end);
    }
    slices
        .into_iter()
        .map(|s| s.expect("every range split"))
        .collect()
}

/// A critic's regression loss and its derivative for one residual x = Q − y: ½x², or Huber's
/// δ(|x| − ½δ) beyond δ (as `learner::critic_loss`; δ = ∞ never is), each to be averaged
/// over the batch.
fn regression(residual: f32, huber_delta: f32) -> (f32, f32) {
    if residual.abs() >= huber_delta {
        (
            huber_delta * (residual.abs() - 0.5 * huber_delta),
            huber_delta * residual.signum(),
        )
    } else {
        (0.5 * residual * residual, residual)
    }
}

/// SAC's update, written out ([module docs](self)).
pub struct MlpSac {
    actor: Actor,
    critics: Vec<Critic>,
    /// Every buffer an update fills, kept for the next: an update allocates none of them (only
    /// a few index vectors and libtorch's noise draws), and writes each value it reads first.
    workspace: Workspace,
}

/// The passes, scratch and gradients of one update.
struct Workspace {
    /// π's pass over s′ (the target's a′) and over s (the actor's ã).
    next: ActorPass,
    policy: ActorPass,
    /// Each critic's pass: over (s′, a′) for the target, then over (s, a) and (s, ã).
    target_passes: Vec<CriticPass>,
    passes: Vec<CriticPass>,
    scratch: Scratch,
    /// min_j Q̄_j(s′, a′), y, ∂J_Q/∂Q, the actor's q and ∂q/∂Q_j, ∂q/∂ã and one critic's part.
    next_q: Vec<f32>,
    target: Vec<f32>,
    dq: Vec<f32>,
    lowest: Vec<usize>,
    estimate: Vec<f32>,
    weights: Vec<f32>,
    dq_da: Vec<f32>,
    da: Vec<f32>,
    /// The flat gradients handed to the optimisers (every value written each update).
    critic_gradient: Tensor,
    actor_gradient: Tensor,
}

/// The parameters `layers` hold, weights and biases.
fn parameter_count<'a>(layers: impl IntoIterator<Item = &'a Dense>) -> usize {
    layers
        .into_iter()
        .map(|layer| layer.inputs * layer.outputs + layer.outputs)
        .sum()
}

impl MlpSac {
    /// The written-out update for `nets`, or why it does not apply to them.
    pub fn new(
        nets: &Networks<QCritic>,
        architecture: &Architecture,
        action_dim: usize,
    ) -> Result<Self, &'static str> {
        if nets.device != Device::Cpu {
            return Err("it runs on the CPU");
        }
        if architecture.input.images.is_some() {
            return Err("it has no CNN");
        }
        if architecture.critic_layer_norm {
            return Err("it has no layer normalisation");
        }
        if architecture.hidden.is_empty() {
            return Err("it needs a hidden layer");
        }
        let states = architecture.input.floats;
        let hidden = &architecture.hidden;
        let layout = nets.actor_optimizer.layout();
        let offsets: HashMap<String, usize> = layout
            .iter()
            .map(|(name, (offset, _))| (name.clone(), *offset))
            .collect();
        let width = *hidden.last().expect("checked above") as usize;
        let actor = Actor {
            hidden: Hidden::new(&offsets, "actor.body", states, hidden),
            mean: Dense::new(&offsets, "actor.mean", width, action_dim),
            log_std: Dense::new(&offsets, "actor.log_std", width, action_dim),
        };
        let layout = nets.critic_optimizer.layout();
        let critics: Vec<Critic> = (1..=nets.critics.len())
            .map(|i| {
                let prefix = format!("critic.q{i}");
                let own: Vec<_> = layout
                    .iter()
                    .filter(|(name, _)| name.starts_with(&format!("{prefix}.")))
                    .collect();
                let start = own
                    .iter()
                    .map(|(_, (offset, _))| *offset)
                    .min()
                    .expect("variables");
                let end = own
                    .iter()
                    .map(|(_, (offset, len))| offset + len)
                    .max()
                    .expect("variables");
                let length: usize = own.iter().map(|(_, (_, len))| len).sum();
                assert_eq!(length, end - start, "a critic's variables lie together");
                let offsets: HashMap<String, usize> = own
                    .iter()
                    .map(|(name, (offset, _))| ((*name).clone(), offset - start))
                    .collect();
                let critic = Hidden::new(&offsets, &prefix, states + action_dim, hidden);
                Critic {
                    out: Dense::new(&offsets, &format!("{prefix}.out"), critic.width(), 1),
                    hidden: critic,
                    range: start..end,
                    state_width: states,
                }
            })
            .collect();
        // The gradients are written layer by layer and never cleared: each parameter must be
        // a layer's.
        let actor_layers = actor
            .hidden
            .layers
            .iter()
            .chain([&actor.mean, &actor.log_std]);
        let critic_layers = critics
            .iter()
            .flat_map(|q| q.hidden.layers.iter().chain([&q.out]));
        let (actor_length, critic_length) = (
            nets.actor_optimizer.parameters().numel(),
            nets.critic_optimizer.parameters().numel(),
        );
        if parameter_count(actor_layers) != actor_length
            || parameter_count(critic_layers) != critic_length
        {
            return Err("its networks hold only dense layers");
        }
        let passes = || (0..critics.len()).map(|_| CriticPass::default()).collect();
        let workspace = Workspace {
            next: ActorPass::default(),
            policy: ActorPass::default(),
            target_passes: passes(),
            passes: passes(),
            scratch: Scratch::default(),
            next_q: Vec::new(),
            target: Vec::new(),
            dq: Vec::new(),
            lowest: Vec::new(),
            estimate: Vec::new(),
            weights: Vec::new(),
            dq_da: Vec::new(),
            da: Vec::new(),
            critic_gradient: zeros(critic_length),
            actor_gradient: zeros(actor_length),
        };
        Ok(Self {
            actor,
            critics,
            workspace,
        })
    }

    /// One update of [`crate::sac::Sac::update_on`], the same equations and the same random
    /// draws (the noise from libtorch's generator in the same order, REDQ's subset from `rng`).
    pub fn update(
        &mut self,
        nets: &mut Networks<QCritic>,
        c: &LearnerConfig,
        batch: &Batch,
        rng: &mut ChaCha8Rng,
        clock: &mut PhaseClock,
    ) -> UpdateReport {
        let Self {
            actor,
            critics,
            workspace: w,
        } = self;
        let rows = batch.rewards.size()[0] as usize;
        let action_width = actor.mean.outputs;
        let draw_noise = |noise: &mut Vec<f32>| {
            let shape = [rows as i64, action_width as i64];
            noise.clear();
            noise.extend_from_slice(floats(&Tensor::randn(shape, (Kind::Float, Device::Cpu))));
        };
        let alpha = nets.entropy.alpha().double_value(&[0]) as f32;
        let contiguous = |t: &Tensor| t.contiguous();
        let (states, actions) = (
            contiguous(&batch.observations.floats),
            contiguous(&batch.actions),
        );
        let (next_states, rewards) = (
            contiguous(&batch.next_observations.floats),
            contiguous(&batch.rewards),
        );
        let terminals = contiguous(&batch.terminals);
        let (states, actions, next_states) =
            (floats(&states), floats(&actions), floats(&next_states));
        let (gamma, reward_scale) = (c.gamma as f32, c.reward_scale as f32);

        // y = s·r + γ(1 − d)(min_{j∈M} Q̄_j(s′, a′) − α log π(a′|s′)), a′ ~ π(·|s′)   (eq. 3, 5)
        draw_noise(&mut w.next.noise);
        let actor_parameters = floats(nets.actor_optimizer.parameters());
        actor.sample(actor_parameters, next_states, rows, &mut w.next);
        let target_parameters = floats(nets.target_parameters());
        w.next_q.clear();
        w.next_q.resize(rows, f32::INFINITY);
        for j in nets.target_indices(rng) {
            let (critic, pass) = (&critics[j], &mut w.target_passes[j]);
            let own = &target_parameters[critic.range.clone()];
            critic.forward(own, (next_states, &w.next.action), rows, pass);
            for (low, &q) in w.next_q.iter_mut().zip(&pass.q) {
                *low = low.min(q);
            }
        }
        let (rewards, terminals) = (floats(&rewards), floats(&terminals));
        w.target.clear();
        w.target.extend((0..rows).map(|b| {
            let (r, d) = (rewards[b], terminals[b]);
            reward_scale * r + gamma * (1.0 - d) * (w.next_q[b] - alpha * w.next.log_prob[b])
        }));
        clock.lap("target");

        // J_Q = Σ_j ½ E[(Q_j(s, a) − y)²]   (eq. 5; Huber's loss with `huber_delta`)
        let huber = c.huber_delta as f32;
        let parameters = floats(nets.critic_optimizer.parameters());
        let gradient = floats_mut(&mut w.critic_gradient);
        let ranges: Vec<_> = critics.iter().map(|q| q.range.clone()).collect();
        let mut critic_loss = 0.0;
        let each_critic = critics.iter().zip(&mut w.passes);
        for ((critic, pass), gradient) in each_critic.zip(split_ranges(gradient, &ranges)) {
            let own = &parameters[critic.range.clone()];
            critic.forward(own, (states, actions), rows, pass);
            w.dq.clear();
            for (q, y) in pass.q.iter().zip(&w.target) {
                let (loss, slope) = regression(q - y, huber);
                critic_loss += f64::from(loss) / rows as f64;
                w.dq.push(slope / rows as f32);
            }
            critic.backward(own, pass, &w.dq, rows, &mut w.scratch, Some(gradient), None);
        }
        clock.lap("critics");
        nets.critic_optimizer
            .step(w.critic_gradient.shallow_clone());
        clock.lap("critic Adam");

        // J_π = E[α log π(ã|s) − min_j Q_j(s, ã)], ã ~ π(·|s) reparameterised   (eq. 7;
        // REDQ: the mean of the N critics instead of the minimum)
        draw_noise(&mut w.policy.noise);
        let actor_parameters = floats(nets.actor_optimizer.parameters());
        actor.sample(actor_parameters, states, rows, &mut w.policy);
        let parameters = floats(nets.critic_optimizer.parameters());
        for (critic, pass) in critics.iter().zip(&mut w.passes) {
            let own = &parameters[critic.range.clone()];
            critic.forward(own, (states, &w.policy.action), rows, pass);
        }
        // q_b and ∂q_b/∂Q_jb: the lowest critic's Q and 1 for it (SAC), or the mean and 1/N
        // for each (REDQ).
        let passes = &w.passes;
        let n = passes.len();
        w.lowest.clear();
        w.lowest.extend((0..rows).map(|b| {
            (0..n)
                .min_by(|&i, &j| passes[i].q[b].total_cmp(&passes[j].q[b]))
                .expect("critics")
        }));
        let minimum = nets.actor_climbs_the_minimum();
        w.estimate.clear();
        w.estimate.extend((0..rows).map(|b| match minimum {
            true => passes[w.lowest[b]].q[b],
            false => passes.iter().map(|pass| pass.q[b]).sum::<f32>() / n as f32,
        }));
        w.dq_da.clear();
        w.dq_da.resize(rows * action_width, 0.0);
        for (j, (critic, pass)) in critics.iter().zip(passes).enumerate() {
            w.weights.clear();
            w.weights.extend((0..rows).map(|b| match minimum {
                true => f32::from(u8::from(w.lowest[b] == j)),
                false => 1.0 / n as f32,
            }));
            let own = &parameters[critic.range.clone()];
            let da = Some(&mut w.da);
            critic.backward(own, pass, &w.weights, rows, &mut w.scratch, None, da);
            for (sum, d) in w.dq_da.iter_mut().zip(&w.da) {
                *sum += d;
            }
        }
        actor.backward(
            actor_parameters,
            states,
            &w.policy,
            alpha,
            &w.dq_da,
            rows,
            &mut w.scratch,
            floats_mut(&mut w.actor_gradient),
        );
        let actor_loss = (0..rows)
            .map(|b| f64::from(alpha * w.policy.log_prob[b] - w.estimate[b]))
            .sum::<f64>()
            / rows as f64;
        clock.lap("actor");
        nets.actor_optimizer.step(w.actor_gradient.shallow_clone());
        clock.lap("actor Adam");
        let log_prob = Tensor::from_slice(&w.policy.log_prob);
        nets.entropy.update(&log_prob);
        nets.polyak(c);
        clock.lap("α and Polyak");
        let entropy = -w.policy.log_prob.iter().map(|&l| f64::from(l)).sum::<f64>() / rows as f64;
        UpdateReport {
            critic_loss,
            actor_loss,
            alpha: f64::from(alpha),
            entropy,
        }
    }
}

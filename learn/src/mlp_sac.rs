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

    /// y = x·Wᵀ + b for `rows` rows of x.
    fn forward(&self, parameters: &[f32], x: &[f32], rows: usize, y: &mut Vec<f32>) {
        let bias = &parameters[self.bias..self.bias + self.outputs];
        y.clear();
        for _ in 0..rows {
            y.extend_from_slice(bias);
        }
        let weight = Operand::transposed(self.weight(parameters), self.inputs);
        let x = Operand::rows(x, self.inputs);
        product(y, (rows, self.outputs, self.inputs), x, weight, true);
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
            let output = &mut after[0];
            layer.forward(parameters, input, rows, output);
            for value in output.iter_mut() {
                *value = value.max(0.0);
            }
        }
    }

    /// Back from g = ∂loss/∂(last output), consumed, through the `outputs` of the forward pass
    /// from `x`: the parameters' gradients into `gradient` when there is one, and ∂loss/∂x for
    /// the columns of `input` into its buffer when asked.
    #[allow(clippy::too_many_arguments)]
    fn backward(
        &self,
        parameters: &[f32],
        x: &[f32],
        outputs: &[Vec<f32>],
        mut g: Vec<f32>,
        rows: usize,
        mut gradient: Option<&mut [f32]>,
        input: Option<(Range<usize>, &mut Vec<f32>)>,
    ) {
        let mut below = Vec::new();
        for (l, layer) in self.layers.iter().enumerate().rev() {
            // ReLU′: the gradient passes where the output is positive (a select, not a
            // branch: half the outputs are 0, and a branch would mispredict on each).
            for (g, &h) in g.iter_mut().zip(&outputs[l]) {
                *g = if h > 0.0 { *g } else { 0.0 };
            }
            let layer_input = if l == 0 { x } else { &outputs[l - 1] };
            if let Some(gradient) = gradient.as_deref_mut() {
                layer.parameter_gradients(layer_input, &g, rows, gradient);
            }
            if l > 0 {
                layer.input_gradient(parameters, &g, rows, 0..layer.inputs, &mut below);
                std::mem::swap(&mut g, &mut below);
            } else if let Some((columns, dx)) = input {
                layer.input_gradient(parameters, &g, rows, columns, dx);
                return;
            }
        }
    }
}

/// ∂loss/∂h for a head y = h·Wᵀ + b given ∂loss/∂y: g·W, summed over the heads given.
fn heads_input_gradient(parameters: &[f32], heads: &[(&Dense, &[f32])], rows: usize) -> Vec<f32> {
    let width = heads[0].0.inputs;
    let mut sum = vec![0.0; rows * width];
    for (head, g) in heads {
        let weight = Operand::rows(head.weight(parameters), head.inputs);
        product(
            &mut sum,
            (rows, width, head.outputs),
            Operand::rows(g, head.outputs),
            weight,
            true,
        );
    }
    sum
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
    /// Q(s, a) for the rows of `states` and `actions`, from this critic's own `parameters`.
    fn forward(
        &self,
        parameters: &[f32],
        (states, actions): (&[f32], &[f32]),
        rows: usize,
    ) -> CriticPass {
        let mut pass = CriticPass::default();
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
        self.out.forward(parameters, features, rows, &mut pass.q);
        pass
    }

    /// Back from ∂loss/∂Q: the parameters' gradients into `gradient`, or ∂loss/∂a into `da`.
    fn backward(
        &self,
        parameters: &[f32],
        pass: &CriticPass,
        dq: &[f32],
        rows: usize,
        mut gradient: Option<&mut [f32]>,
        da: Option<&mut Vec<f32>>,
    ) {
        let features = pass.outputs.last().expect("at least one hidden layer");
        if let Some(gradient) = gradient.as_deref_mut() {
            self.out.parameter_gradients(features, dq, rows, gradient);
        }
        let g = heads_input_gradient(parameters, &[(&self.out, dq)], rows);
        let inputs = self.hidden.layers[0].inputs;
        let action_columns = da.map(|da| (self.state_width..inputs, da));
        self.hidden.backward(
            parameters,
            &pass.input,
            &pass.outputs,
            g,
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
struct ActorPass {
    outputs: Vec<Vec<f32>>,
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
    fn sample(
        &self,
        parameters: &[f32],
        states: &[f32],
        rows: usize,
        noise: Vec<f32>,
    ) -> ActorPass {
        let mut outputs = Vec::new();
        self.hidden.forward(parameters, states, rows, &mut outputs);
        let features = outputs.last().expect("at least one hidden layer");
        let (mut mean, mut raw_log_std) = (Vec::new(), Vec::new());
        self.mean.forward(parameters, features, rows, &mut mean);
        self.log_std
            .forward(parameters, features, rows, &mut raw_log_std);
        let width = self.mean.outputs;
        let half_log_two_pi = 0.5 * (2.0 * std::f32::consts::PI).ln();
        let mut action = Vec::with_capacity(rows * width);
        let mut log_prob = vec![0.0; rows];
        for (i, ((&mu, &raw), &epsilon)) in mean.iter().zip(&raw_log_std).zip(&noise).enumerate() {
            let log_std = raw.clamp(LOG_STD_MIN, LOG_STD_MAX);
            let u = mu + log_std.exp() * epsilon;
            let gaussian = -0.5 * epsilon * epsilon - log_std - half_log_two_pi;
            let squash = 2.0 * (std::f32::consts::LN_2 - u - softplus(-2.0 * u));
            log_prob[i / width] += gaussian - squash;
            action.push(u.tanh());
        }
        ActorPass {
            outputs,
            raw_log_std,
            noise,
            action,
            log_prob,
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
        gradient: &mut [f32],
    ) {
        let scale = 1.0 / rows as f32;
        let mut d_mean = Vec::with_capacity(dq_da.len());
        let mut d_log_std = Vec::with_capacity(dq_da.len());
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
            .parameter_gradients(features, &d_mean, rows, gradient);
        self.log_std
            .parameter_gradients(features, &d_log_std, rows, gradient);
        let heads = [(&self.mean, &d_mean[..]), (&self.log_std, &d_log_std[..])];
        let g = heads_input_gradient(parameters, &heads, rows);
        self.hidden.backward(
            parameters,
            states,
            &pass.outputs,
            g,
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
/// δ(|x| − ½δ) beyond δ (as `learner::critic_loss`), each to be averaged over the batch.
fn regression(residual: f32, huber_delta: Option<f32>) -> (f32, f32) {
    match huber_delta {
        Some(delta) if residual.abs() >= delta => (
            delta * (residual.abs() - 0.5 * delta),
            delta * residual.signum(),
        ),
        _ => (0.5 * residual * residual, residual),
    }
}

/// SAC's update, written out ([module docs](self)).
pub struct MlpSac {
    actor: Actor,
    critics: Vec<Critic>,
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
        let critics = (1..=nets.critics.len())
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
        Ok(Self { actor, critics })
    }

    /// One update of [`crate::sac::Sac::update_on`], the same equations and the same random
    /// draws (the noise from libtorch's generator in the same order, REDQ's subset from `rng`).
    pub fn update(
        &self,
        nets: &mut Networks<QCritic>,
        c: &LearnerConfig,
        batch: &Batch,
        rng: &mut ChaCha8Rng,
        clock: &mut PhaseClock,
    ) -> UpdateReport {
        let rows = batch.rewards.size()[0] as usize;
        let action_width = self.actor.mean.outputs;
        let noise = || {
            let shape = [rows as i64, action_width as i64];
            floats(&Tensor::randn(shape, (Kind::Float, Device::Cpu))).to_vec()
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
        let next = self.actor.sample(
            floats(nets.actor_optimizer.parameters()),
            next_states,
            rows,
            noise(),
        );
        let target_parameters = floats(nets.target_parameters());
        let next_q = nets
            .target_indices(rng)
            .into_iter()
            .map(|j| {
                let critic = &self.critics[j];
                critic
                    .forward(
                        &target_parameters[critic.range.clone()],
                        (next_states, &next.action),
                        rows,
                    )
                    .q
            })
            .reduce(|low, q| low.iter().zip(&q).map(|(a, b)| a.min(*b)).collect())
            .expect("at least one target critic");
        let (rewards, terminals) = (floats(&rewards), floats(&terminals));
        let target: Vec<f32> = (0..rows)
            .map(|b| {
                let (r, d) = (rewards[b], terminals[b]);
                reward_scale * r + gamma * (1.0 - d) * (next_q[b] - alpha * next.log_prob[b])
            })
            .collect();
        clock.lap("target");

        // J_Q = Σ_j ½ E[(Q_j(s, a) − y)²]   (eq. 5; Huber's loss with `huber_delta`)
        let huber = c.huber_delta.map(|delta| delta as f32);
        let parameters = floats(nets.critic_optimizer.parameters());
        let mut gradient_tensor = zeros(parameters.len());
        let gradient = floats_mut(&mut gradient_tensor);
        let ranges: Vec<_> = self.critics.iter().map(|q| q.range.clone()).collect();
        let mut critic_loss = 0.0;
        for (critic, gradient) in self.critics.iter().zip(split_ranges(gradient, &ranges)) {
            let own = &parameters[critic.range.clone()];
            let pass = critic.forward(own, (states, actions), rows);
            let mut dq = Vec::with_capacity(rows);
            for (q, y) in pass.q.iter().zip(&target) {
                let (loss, slope) = regression(q - y, huber);
                critic_loss += f64::from(loss) / rows as f64;
                dq.push(slope / rows as f32);
            }
            critic.backward(own, &pass, &dq, rows, Some(gradient), None);
        }
        clock.lap("critics");
        nets.critic_optimizer.step(gradient_tensor);
        clock.lap("critic Adam");

        // J_π = E[α log π(ã|s) − min_j Q_j(s, ã)], ã ~ π(·|s) reparameterised   (eq. 7;
        // REDQ: the mean of the N critics instead of the minimum)
        let actor_parameters = floats(nets.actor_optimizer.parameters());
        let policy = self.actor.sample(actor_parameters, states, rows, noise());
        let parameters = floats(nets.critic_optimizer.parameters());
        let passes: Vec<CriticPass> = self
            .critics
            .iter()
            .map(|critic| {
                critic.forward(
                    &parameters[critic.range.clone()],
                    (states, &policy.action),
                    rows,
                )
            })
            .collect();
        // q_b and ∂q_b/∂Q_jb: the lowest critic's Q and 1 for it (SAC), or the mean and 1/N
        // for each (REDQ).
        let n = passes.len();
        let lowest: Vec<usize> = (0..rows)
            .map(|b| {
                (0..n)
                    .min_by(|&i, &j| passes[i].q[b].total_cmp(&passes[j].q[b]))
                    .expect("critics")
            })
            .collect();
        let minimum = nets.actor_climbs_the_minimum();
        let estimate: Vec<f32> = (0..rows)
            .map(|b| match minimum {
                true => passes[lowest[b]].q[b],
                false => passes.iter().map(|pass| pass.q[b]).sum::<f32>() / n as f32,
            })
            .collect();
        let mut dq_da = vec![0.0; rows * action_width];
        let mut da = Vec::new();
        for (j, (critic, pass)) in self.critics.iter().zip(&passes).enumerate() {
            let weights: Vec<f32> = (0..rows)
                .map(|b| match minimum {
                    true => f32::from(u8::from(lowest[b] == j)),
                    false => 1.0 / n as f32,
                })
                .collect();
            critic.backward(
                &parameters[critic.range.clone()],
                pass,
                &weights,
                rows,
                None,
                Some(&mut da),
            );
            for (sum, d) in dq_da.iter_mut().zip(&da) {
                *sum += d;
            }
        }
        let mut gradient = zeros(actor_parameters.len());
        self.actor.backward(
            actor_parameters,
            states,
            &policy,
            alpha,
            &dq_da,
            rows,
            floats_mut(&mut gradient),
        );
        let actor_loss = (0..rows)
            .map(|b| f64::from(alpha * policy.log_prob[b] - estimate[b]))
            .sum::<f64>()
            / rows as f64;
        clock.lap("actor");
        nets.actor_optimizer.step(gradient);
        clock.lap("actor Adam");
        let log_prob = Tensor::from_slice(&policy.log_prob);
        nets.entropy.update(&log_prob);
        nets.polyak(c.tau);
        clock.lap("α and Polyak");
        UpdateReport {
            critic_loss,
            actor_loss,
            alpha: f64::from(alpha),
            entropy: -policy.log_prob.iter().map(|&l| f64::from(l)).sum::<f64>() / rows as f64,
        }
    }
}

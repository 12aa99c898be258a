//! The two layers a policy is made of, over plain `f32` slices: a dense layer (a
//! matrix–vector product for one observation) and a stride-2 convolution (im2col, then one
//! matrix product through `matrixmultiply`'s SIMD kernels). Weights keep libtorch's layouts:
//! `[out, in]` and `[out, in, k, k]`, row-major.

/// y = W x + b, W of shape `[out, in]`.
#[derive(Clone, Debug)]
pub struct Dense {
    pub weight: Vec<f32>,
    pub bias: Vec<f32>,
    pub inputs: usize,
}

impl Dense {
    pub fn forward(&self, x: &[f32]) -> Vec<f32> {
        debug_assert_eq!(x.len(), self.inputs);
        self.weight
            .chunks_exact(self.inputs)
            .zip(&self.bias)
            .map(|(row, bias)| dot(row, x) + bias)
            .collect()
    }
}

/// Σ aᵢbᵢ in eight independent lanes, so that the compiler vectorises it.
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut lanes = [0.0f32; 8];
    let (a_chunks, b_chunks) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f32 = a_chunks
        .remainder()
        .iter()
        .zip(b_chunks.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in a_chunks.zip(b_chunks) {
        for lane in 0..8 {
            lanes[lane] += x[lane] * y[lane];
        }
    }
    lanes.iter().sum::<f32>() + tail
}

/// A convolution of stride `stride` without padding, `[out, in, k, k]` weights.
#[derive(Clone, Debug)]
pub struct Conv2d {
    pub weight: Vec<f32>,
    pub bias: Vec<f32>,
    pub in_channels: usize,
    pub kernel: usize,
    pub stride: usize,
}

impl Conv2d {
    pub fn out_channels(&self) -> usize {
        self.bias.len()
    }

    pub fn output_side(&self, side: usize) -> usize {
        (side - self.kernel) / self.stride + 1
    }

    /// `[out, side′, side′]` feature maps of `[in, side, side]` inputs.
    pub fn forward(&self, x: &[f32], side: usize, columns: &mut Vec<f32>) -> Vec<f32> {
        let (k, stride, out_side) = (self.kernel, self.stride, self.output_side(side));
        let patch = self.in_channels * k * k;
        let positions = out_side * out_side;
        // im2col: row (c, i, j) of the patch, column (row, col) of the output position.
        columns.clear();
        columns.resize(patch * positions, 0.0);
        for c in 0..self.in_channels {
            let plane = &x[c * side * side..(c + 1) * side * side];
            for i in 0..k {
                for j in 0..k {
                    let row = &mut columns[((c * k + i) * k + j) * positions..][..positions];
                    for out_row in 0..out_side {
                        let source = &plane[(out_row * stride + i) * side + j..];
                        for out_col in 0..out_side {
                            row[out_row * out_side + out_col] = source[out_col * stride];
                        }
                    }
                }
            }
        }
        // Y[out, positions] = W[out, patch] · columns[patch, positions] + b
        let mut y: Vec<f32> = self
            .bias
            .iter()
            .flat_map(|&b| std::iter::repeat_n(b, positions))
            .collect();
        let out = self.out_channels();
        // SAFETY: the three slices hold out×patch, patch×positions and out×positions floats,
        // row-major, as the strides say.
        unsafe {
            matrixmultiply::sgemm(
                out,
                patch,
                positions,
                1.0,
                self.weight.as_ptr(),
                patch as isize,
                1,
                columns.as_ptr(),
                positions as isize,
                1,
                1.0,
                y.as_mut_ptr(),
                positions as isize,
                1,
            );
        }
        y
    }
}

pub fn relu(x: &mut [f32]) {
    for v in x {
        *v = v.max(0.0);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_dense_layer_is_the_matrix_vector_product_plus_bias() {
        // W = [[1, 2, 3], [4, 5, 6]], x = [1, 0, −1], b = [0.5, −0.5]
        let dense = Dense {
            weight: vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0],
            bias: vec![0.5, -0.5],
            inputs: 3,
        };
        assert_eq!(dense.forward(&[1.0, 0.0, -1.0]), vec![-1.5, -2.5]);
    }

    #[test]
    fn the_dot_product_counts_every_element_past_the_lanes() {
        let a: Vec<f32> = (1..=11).map(|v| v as f32).collect();
        let ones = vec![1.0; 11];
        assert_eq!(dot(&a, &ones), 66.0);
    }

    #[test]
    fn a_stride_two_convolution_sums_each_patch() {
        // One 4×4 input channel 0..16, one 2×2 kernel of ones, stride 2: each output is the sum
        // of a 2×2 block.
        let conv = Conv2d {
            weight: vec![1.0; 4],
            bias: vec![1.0],
            in_channels: 1,
            kernel: 2,
            stride: 2,
        };
        let x: Vec<f32> = (0..16).map(|v| v as f32).collect();
        let y = conv.forward(&x, 4, &mut Vec::new());
        // blocks: (0+1+4+5), (2+3+6+7), (8+9+12+13), (10+11+14+15), each + bias 1
        assert_eq!(y, vec![11.0, 19.0, 43.0, 51.0]);
    }
}

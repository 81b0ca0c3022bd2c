//! UniPC multistep sampler, re-implemented from diffusers' `UniPCMultistepScheduler`
//! (docs/contract.md section 3): predictor UniP and corrector UniC in their B(h)
//! forms, x0 prediction, linspace timesteps, a final sigma of 0, lower-order warm-up
//! and final steps.
//!
//! Split in two so batching stays cheap: a [`Schedule`] (timesteps, sigmas, alphas,
//! lambdas) depends only on the config and the number of steps and is shared by every
//! row with that step count; a [`State`] is one row's history (the last model outputs
//! and the sample before the last predictor). The sigma table is diffusers' float32
//! one (see [`alphas_cumprod`]); everything after it (alphas, lambdas, the B(h)
//! coefficients, each element update) runs in f64 and is stored as f32. diffusers does
//! that algebra in float32; the two agree within 1e-5 (tests/unipc.rs replays recorded
//! diffusers traces).

use std::fmt;

/// `solver_type`: how B(h) is chosen.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SolverType {
    /// `B(h) = h`
    Bh1,
    /// `B(h) = e^h - 1`
    Bh2,
}

/// What the model outputs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Prediction {
    /// x0 (diffusers' "sample")
    Sample,
    /// the noise (diffusers' "epsilon")
    Epsilon,
}

/// The sampler configuration. Only the parts of diffusers' config that the bundle
/// format can express; betas are linear, timesteps linspace, final sigma 0,
/// `predict_x0` true, no thresholding.
#[derive(Debug, Clone, PartialEq)]
pub struct Config {
    pub num_train_timesteps: usize,
    pub beta_start: f64,
    pub beta_end: f64,
    pub solver_order: usize,
    pub solver_type: SolverType,
    pub lower_order_final: bool,
    pub prediction: Prediction,
    /// Step indices whose following corrector is skipped (diffusers' `disable_corrector`).
    pub disable_corrector: Vec<usize>,
}

impl Default for Config {
    /// The contract's configuration.
    fn default() -> Config {
        Config {
            num_train_timesteps: 1000,
            beta_start: 1e-4,
            beta_end: 0.02,
            solver_order: 2,
            solver_type: SolverType::Bh2,
            lower_order_final: true,
            prediction: Prediction::Sample,
            disable_corrector: Vec::new(),
        }
    }
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ConfigError(pub String);

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for ConfigError {}

impl Config {
    pub fn validate(&self) -> Result<(), ConfigError> {
        if self.num_train_timesteps < 2 {
            return Err(ConfigError(format!(
                "num_train_timesteps must be >= 2, got {}",
                self.num_train_timesteps
            )));
        }
        if !(self.beta_start > 0.0 && self.beta_end < 1.0 && self.beta_start <= self.beta_end) {
            return Err(ConfigError(format!(
                "betas must satisfy 0 < beta_start <= beta_end < 1, got {} .. {}",
                self.beta_start, self.beta_end
            )));
        }
        if !(1..=3).contains(&self.solver_order) {
            return Err(ConfigError(format!(
                "solver_order must be 1, 2 or 3, got {}",
                self.solver_order
            )));
        }
        Ok(())
    }
}

/// The per-step-count part of the sampler: timesteps and the noise schedule at them.
#[derive(Debug, Clone)]
pub struct Schedule {
    config: Config,
    /// The integer timesteps, one per step (what the denoiser's `t` receives).
    pub timesteps: Vec<i64>,
    /// sigma = sqrt((1 - abar) / abar) (float32, as diffusers) at each timestep, then
    /// the final 0 (len steps + 1).
    pub sigmas: Vec<f64>,
    /// alpha_t = 1 / sqrt(sigma^2 + 1), sigma_t = sigma * alpha_t, lambda = ln alpha_t - ln sigma_t.
    alpha: Vec<f64>,
    sigma_t: Vec<f64>,
    lambda: Vec<f64>,
}

/// `round(linspace(0, T-1, steps+1))` reversed, the last (0) dropped; numpy rounds half to even.
pub fn linspace_timesteps(num_train_timesteps: usize, steps: usize) -> Vec<i64> {
    let end = (num_train_timesteps - 1) as f64;
    let n = steps + 1;
    let mut ts: Vec<i64> = (0..n)
        .map(|i| {
            // numpy's linspace: start + i * step, the last value exactly `end`
            let v = if i == n - 1 {
                end
            } else {
                i as f64 * (end / steps as f64)
            };
            v.round_ties_even() as i64
        })
        .collect();
    ts.reverse();
    ts.pop();
    ts
}

/// diffusers' `alphas_cumprod` table of linear betas, indexed by timestep, as the
/// float32 values diffusers holds: betas and `1 - beta` in float32, the running
/// product accumulated in f64 (as torch's CPU `cumprod` does) and rounded to float32.
pub fn alphas_cumprod(config: &Config) -> Vec<f32> {
    let t = config.num_train_timesteps;
    let mut out = Vec::with_capacity(t);
    let mut acc = 1.0f64;
    for i in 0..t {
        let beta = (config.beta_start
            + (config.beta_end - config.beta_start) * (i as f64) / ((t - 1) as f64))
            as f32;
        acc *= (1.0f32 - beta) as f64;
        out.push(acc as f32);
    }
    out
}

/// diffusers' sigma at a timestep: `((1 - abar) / abar) ** 0.5` in float32. Near t = 0
/// the float32 `1 - abar` keeps few digits; matching the reference means matching this
/// rounding, not computing the exact value (which differs by up to 1e-4 relative).
fn sigma_f32(abar: f32) -> f32 {
    ((1.0f32 - abar) / abar).sqrt()
}

impl Schedule {
    /// diffusers' `set_timesteps(steps)`. `steps` must be >= 1 and at most
    /// `num_train_timesteps`; the config must be valid.
    pub fn new(config: &Config, steps: usize) -> Result<Schedule, ConfigError> {
        config.validate()?;
        if steps == 0 || steps > config.num_train_timesteps {
            return Err(ConfigError(format!(
                "steps must be in 1..={}, got {steps}",
                config.num_train_timesteps
            )));
        }
        let acp = alphas_cumprod(config);
        let timesteps = linspace_timesteps(config.num_train_timesteps, steps);
        let mut sigmas: Vec<f64> = timesteps
            .iter()
            .map(|&t| sigma_f32(acp[t as usize]) as f64)
            .collect();
        sigmas.push(0.0);
        let alpha: Vec<f64> = sigmas.iter().map(|s| 1.0 / (s * s + 1.0).sqrt()).collect();
        let sigma_t: Vec<f64> = sigmas.iter().zip(&alpha).map(|(s, a)| s * a).collect();
        let lambda: Vec<f64> = alpha
            .iter()
            .zip(&sigma_t)
            .map(|(a, s)| a.ln() - s.ln())
            .collect();
        Ok(Schedule {
            config: config.clone(),
            timesteps,
            sigmas,
            alpha,
            sigma_t,
            lambda,
        })
    }

    pub fn steps(&self) -> usize {
        self.timesteps.len()
    }

    pub fn config(&self) -> &Config {
        &self.config
    }

    /// The B(h) coefficients of one update from sigma index `s0` to `t` of the given order:
    /// `(h_phi_1, B_h, b)` with `b` of length `order`.
    fn coefficients(&self, s0: usize, t: usize, order: usize) -> (f64, f64, f64, Vec<f64>) {
        let h = self.lambda[t] - self.lambda[s0];
        let hh = -h; // predict_x0
        let h_phi_1 = hh.exp_m1();
        let mut h_phi_k = h_phi_1 / hh - 1.0;
        let b_h = match self.config.solver_type {
            SolverType::Bh1 => hh,
            SolverType::Bh2 => hh.exp_m1(),
        };
        let mut factorial_i = 1.0f64;
        let mut b = Vec::with_capacity(order);
        for i in 1..=order {
            b.push(h_phi_k * factorial_i / b_h);
            factorial_i *= (i + 1) as f64;
            h_phi_k = h_phi_k / hh - 1.0 / factorial_i;
        }
        (h, h_phi_1, b_h, b)
    }
}

/// One row's sampler state; `step` is called once per timestep of its [`Schedule`].
#[derive(Debug, Clone)]
pub struct State {
    step_index: usize,
    /// The last `solver_order` converted model outputs (x0), oldest first; `None` until filled.
    model_outputs: Vec<Option<Vec<f32>>>,
    /// The sample the last predictor started from (for the next corrector).
    last_sample: Option<Vec<f32>>,
    lower_order_nums: usize,
    /// The order of the last predictor (the next corrector uses it).
    this_order: usize,
    len: usize,
    /// Buffer for the next converted model output (recycled from the oldest history entry).
    spare: Vec<f32>,
}

impl State {
    /// A fresh state for samples of `len` elements (diffusers' state after `set_timesteps`).
    pub fn new(schedule: &Schedule, len: usize) -> State {
        State {
            step_index: 0,
            model_outputs: vec![None; schedule.config.solver_order],
            last_sample: None,
            lower_order_nums: 0,
            this_order: 0,
            len,
            spare: vec![0.0; len],
        }
    }

    /// Index of the next step (0-based).
    pub fn step_index(&self) -> usize {
        self.step_index
    }

    /// Whether every step of the schedule has been taken.
    pub fn is_done(&self, schedule: &Schedule) -> bool {
        self.step_index >= schedule.steps()
    }

    /// The timestep the model must be evaluated at for the next step.
    pub fn timestep(&self, schedule: &Schedule) -> i64 {
        schedule.timesteps[self.step_index.min(schedule.steps() - 1)]
    }

    /// diffusers' `step(model_output, t, sample).prev_sample`: `sample` holds x_t on
    /// entry and the next sample on return.
    ///
    /// Panics if the schedule is exhausted or the lengths differ (caller bugs).
    pub fn step(&mut self, schedule: &Schedule, model_output: &[f32], sample: &mut [f32]) {
        assert!(
            !self.is_done(schedule),
            "UniPC step past the end of the schedule"
        );
        assert_eq!(model_output.len(), self.len);
        assert_eq!(sample.len(), self.len);
        let cfg = &schedule.config;
        let order = cfg.solver_order;
        let i = self.step_index;

        // convert_model_output
        let mut m_t = std::mem::take(&mut self.spare);
        m_t.resize(self.len, 0.0);
        match cfg.prediction {
            Prediction::Sample => m_t.copy_from_slice(model_output),
            Prediction::Epsilon => {
                let (a, s) = (schedule.alpha[i], schedule.sigma_t[i]);
                for ((m, &x), &e) in m_t.iter_mut().zip(sample.iter()).zip(model_output) {
                    *m = ((x as f64 - s * e as f64) / a) as f32;
                }
            }
        }

        let use_corrector =
            i > 0 && !cfg.disable_corrector.contains(&(i - 1)) && self.last_sample.is_some();
        if use_corrector {
            self.corrector(schedule, &m_t, sample);
        }

        // shift the history; the oldest buffer becomes the next spare
        let oldest = self.model_outputs.remove(0);
        self.model_outputs.push(Some(m_t));
        self.spare = oldest.unwrap_or_default();

        let mut this_order = if cfg.lower_order_final {
            order.min(schedule.steps() - i)
        } else {
            order
        };
        this_order = this_order.min(self.lower_order_nums + 1);
        self.this_order = this_order;

        match &mut self.last_sample {
            Some(v) => v.copy_from_slice(sample),
            None => self.last_sample = Some(sample.to_vec()),
        }
        self.predictor(schedule, sample);

        if self.lower_order_nums < order {
            self.lower_order_nums += 1;
        }
        self.step_index += 1;
    }

    /// History entry `k` back from the newest (0 = newest).
    fn hist(&self, k: usize) -> &[f32] {
        let n = self.model_outputs.len();
        self.model_outputs[n - 1 - k]
            .as_deref()
            .expect("UniPC history entry present for the order used")
    }

    /// UniP: `sample` (x at sigma index i) -> x at sigma index i + 1, in place.
    /// `hist(0)` is the model output of this step.
    fn predictor(&self, schedule: &Schedule, sample: &mut [f32]) {
        let i = self.step_index;
        let order = self.this_order;
        let (t, s0) = (i + 1, i);
        let (h, h_phi_1, b_h, b) = schedule.coefficients(s0, t, order);
        let rks: Vec<f64> = (1..order)
            .map(|k| (schedule.lambda[i - k] - schedule.lambda[s0]) / h)
            .collect();
        let rhos: Vec<f64> = match order {
            0 | 1 => Vec::new(),
            2 => vec![0.5],
            _ => {
                let m = order - 1;
                let mat = (0..m)
                    .map(|row| rks.iter().map(|r| r.powi(row as i32)).collect())
                    .collect();
                solve(mat, b[..m].to_vec())
            }
        };
        let c_x = schedule.sigma_t[t] / schedule.sigma_t[s0];
        let a_t = schedule.alpha[t];
        let (c_m0, c_res) = (a_t * h_phi_1, a_t * b_h);
        let m0 = self.hist(0);
        let prev: Vec<&[f32]> = (1..order).map(|k| self.hist(k)).collect();
        for (e, x) in sample.iter_mut().enumerate() {
            let m0e = m0[e] as f64;
            let mut res = 0.0f64;
            for (k, mk) in prev.iter().enumerate() {
                res += rhos[k] * ((mk[e] as f64 - m0e) / rks[k]);
            }
            *x = (c_x * (*x as f64) - c_m0 * m0e - c_res * res) as f32;
        }
    }

    /// UniC: correct `sample` (the last predictor's x at sigma index i) with this
    /// step's model output `m_t`, starting again from `last_sample` (x at index i - 1).
    /// Runs before the history shift: `hist(0)` is the previous step's output.
    fn corrector(&self, schedule: &Schedule, m_t: &[f32], sample: &mut [f32]) {
        let i = self.step_index;
        let order = self.this_order;
        let (t, s0) = (i, i - 1);
        let (h, h_phi_1, b_h, b) = schedule.coefficients(s0, t, order);
        let rks: Vec<f64> = (1..order)
            .map(|k| (schedule.lambda[i - (k + 1)] - schedule.lambda[s0]) / h)
            .collect();
        let rhos: Vec<f64> = if order == 1 {
            vec![0.5]
        } else {
            let mut r_all = rks.clone();
            r_all.push(1.0);
            let mat = (0..order)
                .map(|row| r_all.iter().map(|r| r.powi(row as i32)).collect())
                .collect();
            solve(mat, b)
        };
        let c_x = schedule.sigma_t[t] / schedule.sigma_t[s0];
        let a_t = schedule.alpha[t];
        let (c_m0, c_res) = (a_t * h_phi_1, a_t * b_h);
        let m0 = self.hist(0);
        let prev: Vec<&[f32]> = (1..order).map(|k| self.hist(k)).collect();
        let x_last = self
            .last_sample
            .as_deref()
            .expect("corrector needs the last sample");
        let r_last = rhos[order - 1];
        for (e, x) in sample.iter_mut().enumerate() {
            let m0e = m0[e] as f64;
            let mut res = 0.0f64;
            for (k, mk) in prev.iter().enumerate() {
                res += rhos[k] * ((mk[e] as f64 - m0e) / rks[k]);
            }
            res += r_last * (m_t[e] as f64 - m0e);
            *x = (c_x * (x_last[e] as f64) - c_m0 * m0e - c_res * res) as f32;
        }
    }
}

/// Solve a small dense system by Gaussian elimination with partial pivoting.
fn solve(mut a: Vec<Vec<f64>>, mut b: Vec<f64>) -> Vec<f64> {
    let n = b.len();
    for col in 0..n {
        let piv = (col..n)
            .max_by(|&p, &q| a[p][col].abs().total_cmp(&a[q][col].abs()))
            .unwrap_or(col);
        a.swap(col, piv);
        b.swap(col, piv);
        let (top, rest) = a.split_at_mut(col + 1);
        let pivot_row = &top[col];
        for (r, row) in rest.iter_mut().enumerate() {
            let f = row[col] / pivot_row[col];
            for (x, p) in row[col..].iter_mut().zip(&pivot_row[col..]) {
                *x -= f * p;
            }
            b[col + 1 + r] -= f * b[col];
        }
    }
    let mut x = vec![0.0; n];
    for row in (0..n).rev() {
        let mut s = b[row];
        for c in row + 1..n {
            s -= a[row][c] * x[c];
        }
        x[row] = s / a[row][row];
    }
    x
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn linspace_timesteps_match_diffusers() {
        assert_eq!(
            linspace_timesteps(1000, 10),
            vec![999, 899, 799, 699, 599, 500, 400, 300, 200, 100]
        );
        assert_eq!(
            linspace_timesteps(1000, 20),
            vec![
                999, 949, 899, 849, 799, 749, 699, 649, 599, 549, 500, 450, 400, 350, 300, 250,
                200, 150, 100, 50
            ]
        );
        assert_eq!(linspace_timesteps(1000, 1), vec![999]);
    }

    #[test]
    fn the_last_step_returns_the_last_model_output() {
        let cfg = Config::default();
        for steps in [1, 2, 5, 10] {
            let sched = Schedule::new(&cfg, steps).unwrap();
            let mut st = State::new(&sched, 3);
            let mut x = vec![0.3f32, -1.0, 2.0];
            let mut last = vec![0.0f32; 3];
            for j in 0..steps {
                last = vec![0.1 * j as f32, -0.2, 0.05 * j as f32];
                st.step(&sched, &last, &mut x);
            }
            assert!(st.is_done(&sched));
            for e in 0..3 {
                assert!(
                    (x[e] - last[e]).abs() < 1e-6,
                    "steps {steps}: {x:?} vs {last:?}"
                );
            }
        }
    }

    #[test]
    fn a_constant_x0_is_a_fixed_point_at_the_end() {
        // If the model always says x0 = c, the final sample is c.
        let sched = Schedule::new(&Config::default(), 10).unwrap();
        let mut st = State::new(&sched, 2);
        let mut x = vec![1.5f32, -0.7];
        let c = [0.25f32, 0.5];
        while !st.is_done(&sched) {
            st.step(&sched, &c, &mut x);
        }
        assert!((x[0] - 0.25).abs() < 1e-6 && (x[1] - 0.5).abs() < 1e-6);
    }

    #[test]
    fn solve_small_systems() {
        let x = solve(vec![vec![1.0, 1.0], vec![0.5, 1.0]], vec![3.0, 2.0]);
        assert!((x[0] - 2.0).abs() < 1e-12 && (x[1] - 1.0).abs() < 1e-12);
    }

    #[test]
    fn invalid_configs_are_rejected() {
        let cfg = Config {
            solver_order: 0,
            ..Config::default()
        };
        assert!(Schedule::new(&cfg, 10).is_err());
        assert!(Schedule::new(&Config::default(), 0).is_err());
        assert!(Schedule::new(&Config::default(), 1001).is_err());
    }
}

//! L-BFGS against problems with known minimisers.

use detect::DetectError;
use detect::lbfgs::{LbfgsParams, Objective, Termination, minimise};
use nalgebra::{DMatrix, DVector};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// `f(x) = ½ xᵀAx − bᵀx`, minimiser `A⁻¹b` (closed form).
struct Quadratic {
    a: DMatrix<f64>,
    b: DVector<f64>,
}

impl Objective for Quadratic {
    fn dim(&self) -> usize {
        self.b.len()
    }
    fn value_grad(&mut self, x: &[f64], grad: &mut [f64]) -> f64 {
        let x = DVector::from_column_slice(x);
        let ax = &self.a * &x;
        grad.copy_from_slice((&ax - &self.b).as_slice());
        0.5 * x.dot(&ax) - self.b.dot(&x)
    }
}

/// A random SPD matrix with condition number about `cond`.
fn spd(n: usize, cond: f64, rng: &mut ChaCha8Rng) -> DMatrix<f64> {
    let m = DMatrix::from_fn(n, n, |_, _| rng.random_range(-1.0..1.0));
    let q = m.qr().q();
    #[allow(clippy::cast_precision_loss)]
    let eig = DVector::from_fn(n, |i, _| cond.powf(i as f64 / (n - 1) as f64));
    &q * DMatrix::from_diagonal(&eig) * q.transpose()
}

#[test]
fn quadratic_reaches_the_closed_form_minimiser() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    for (n, cond) in [(5, 10.0), (50, 1e3), (200, 1e4)] {
        let a = spd(n, cond, &mut rng);
        let b = DVector::from_fn(n, |_, _| rng.random_range(-1.0..1.0));
        let truth = a.clone().cholesky().expect("SPD").solve(&b);
        let mut q = Quadratic { a, b };
        let mut x = vec![0.0; n];
        let params = LbfgsParams {
            grad_tol: 1e-10,
            rel_f_tol: 0.0,
            max_iter: 5000,
            ..LbfgsParams::default()
        }
        .validate()
        .expect("valid");
        let r = minimise(&mut q, &mut x, params, &|_| true).expect("runs");
        assert_eq!(r.termination, Termination::Gradient, "n = {n}: {r:?}");
        // ‖x − x*‖ ≤ ‖A⁻¹‖·‖∇f‖ ≤ n^½·grad_tol (smallest eigenvalue 1).
        #[allow(clippy::cast_precision_loss)]
        let bound = 1e-10 * (n as f64).sqrt() * 1.01;
        let err = (DVector::from_column_slice(&x) - &truth).norm();
        assert!(
            err <= bound,
            "n = {n}, cond {cond}: error {err:e} > {bound:e}"
        );
    }
}

/// Rosenbrock, `Σ 100(x_{i+1} − x_i²)² + (1 − x_i)²`: minimum 0 at (1, …, 1).
struct Rosenbrock(usize);

impl Objective for Rosenbrock {
    fn dim(&self) -> usize {
        self.0
    }
    fn value_grad(&mut self, x: &[f64], g: &mut [f64]) -> f64 {
        g.fill(0.0);
        let mut f = 0.0;
        for i in 0..self.0 - 1 {
            let t = x[i + 1] - x[i] * x[i];
            f += 100.0 * t * t + (1.0 - x[i]).powi(2);
            g[i] += -400.0 * t * x[i] - 2.0 * (1.0 - x[i]);
            g[i + 1] += 200.0 * t;
        }
        f
    }
}

#[test]
fn rosenbrock_converges_to_its_known_minimum() {
    for n in [2, 10] {
        let mut x: Vec<f64> = (0..n)
            .map(|i| if i % 2 == 0 { -1.2 } else { 1.0 })
            .collect();
        let params = LbfgsParams {
            grad_tol: 1e-9,
            max_iter: 2000,
            ..LbfgsParams::default()
        }
        .validate()
        .expect("valid");
        let r = minimise(&mut Rosenbrock(n), &mut x, params, &|_| true).expect("runs");
        assert!(r.converged(), "{r:?}");
        for v in &x {
            assert!((v - 1.0).abs() < 1e-6, "n = {n}: {x:?}");
        }
        assert!(r.value < 1e-12, "{r:?}");
    }
}

#[test]
fn the_hook_cancels_and_bad_settings_are_named() {
    let mut x = vec![-1.2, 1.0];
    let params = LbfgsParams::default().validate().expect("valid");
    let stop_at_3 = |it: usize| it < 3;
    assert_eq!(
        minimise(&mut Rosenbrock(2), &mut x, params, &stop_at_3),
        Err(DetectError::Cancelled)
    );
    for (p, field) in [
        (
            LbfgsParams {
                memory: 0,
                ..LbfgsParams::default()
            },
            "memory",
        ),
        (
            LbfgsParams {
                grad_tol: f64::NAN,
                ..LbfgsParams::default()
            },
            "grad_tol",
        ),
    ] {
        match p.validate() {
            Err(DetectError::InvalidParam { field: f, .. }) => assert_eq!(f, field),
            other => panic!("{field}: {other:?}"),
        }
    }
}

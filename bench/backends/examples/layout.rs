//! Side check: does the weight layout matter for small-m GEMM?
//! y[16, 256] = x[16, 259] · B, with B either W^T of a row-major [out, in] W
//! (column-major view, as the hand-written MLP uses) or a row-major [in, out] matrix (burn's layout).
use std::time::Instant;

fn time(label: &str, mut f: impl FnMut()) {
    for _ in 0..2000 { f(); }
    let mut v: Vec<f64> = (0..20000).map(|_| { let t = Instant::now(); f(); t.elapsed().as_secs_f64() * 1e6 }).collect();
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    println!("{label}: p50 {:.2} us", v[v.len() / 2]);
}

fn main() {
    let (m, k, n) = (16usize, 259usize, 256usize);
    let x = vec![0.5f32; m * k];
    let w = vec![0.25f32; k * n];
    let mut y = vec![0.0f32; m * n];
    for (name, rsb, csb) in [("[out,in] (B col-major)", 1isize, k as isize), ("[in,out] (B row-major)", n as isize, 1isize)] {
        time(&format!("gemm           {name}"), || unsafe {
            gemm::gemm(m, n, k, y.as_mut_ptr(), 1, n as isize, false, x.as_ptr(), 1, k as isize,
                       w.as_ptr(), csb, rsb, 0.0, 1.0, false, false, false, gemm::Parallelism::None)
        });
        time(&format!("matrixmultiply {name}"), || unsafe {
            matrixmultiply::sgemm(m, k, n, 1.0, x.as_ptr(), k as isize, 1, w.as_ptr(), rsb, csb, 0.0, y.as_mut_ptr(), n as isize, 1)
        });
    }
}

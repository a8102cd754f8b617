use candle_core::Device;
use rand::SeedableRng;
use robofft_model::flow::{flow_matching_loss, gaussian};
use robofft_model::init::random_weights;
use robofft_model::{Params, Pi0, Pi0Config};
use robofft_rl::arena::*;
use robofft_rl::builtin::tiny_io;
use robofft_model::norm_stats::NormStats;

#[test]
fn timing() {
    let dev = Device::Cpu;
    let cfg = Pi0Config::tiny();
    let mut p = Params::new(random_weights(&cfg, 0, &dev).unwrap());
    let _vars = p.make_trainable(|_| true).unwrap();
    let m = Pi0::new(&cfg, &p, &dev).unwrap();
    let io = tiny_io(&cfg, NormStats::neutral(2, 2)).unwrap();
    let arena = Arena::new(ArenaConfig::default(), 64);
    let obs: Vec<_> = (0..64).map(|i| arena.observe(i)).collect();
    let refs: Vec<_> = obs.iter().collect();
    let mut rng = rand::rngs::StdRng::seed_from_u64(0);
    for _ in 0..3 {
        let t0 = std::time::Instant::now();
        let o = io.observation(&refs, &dev).unwrap();
        let t1 = t0.elapsed().as_secs_f64();
        let cache = m.prefix_cache(&o).unwrap();
        let t2 = t0.elapsed().as_secs_f64();
        let a = gaussian(&mut rng, &[64, 5, 8], &dev).unwrap();
        let n = gaussian(&mut rng, &[64, 5, 8], &dev).unwrap();
        let l = flow_matching_loss(&m, &cache, &o.state, &a, &vec![0.5; 64], &n, None).unwrap().per_sample.mean_all().unwrap();
        let t3 = t0.elapsed().as_secs_f64();
        let _g = l.backward().unwrap();
        let t4 = t0.elapsed().as_secs_f64();
        println!("io {:.1}ms prefix {:.1}ms suffix+loss {:.1}ms backward {:.1}ms", t1*1e3, (t2-t1)*1e3, (t3-t2)*1e3, (t4-t3)*1e3);
    }
}

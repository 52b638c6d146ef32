//! The two-phase bandit at three learning rates, five seeds each: the learning-rate record of
//! docs/decisions.md. `cargo run --release -p hexgait-agents --example lr_bandit`.

fn main() -> Result<(), hexgait_agents::AgentError> {
    for lr in [3e-4, 3e-3, 1e-2] {
        let mut wins = 0;
        for seed in 0..5 {
            wins += usize::from(hexgait_agents::bandit::train_bandit(lr, seed, 400)?.solved(0.15));
        }
        println!("lr {lr:e}: solved {wins}/5 seeds in 400 updates");
    }
    Ok(())
}

//! Top views of fields and plans as SVG (Fig. 3 and Fig. 4): piles in yellow (darker is higher),
//! the start as a green square, the target area as a red circle, the centre-of-mass path and the
//! footholds in red, the body outline of each stance in blue.

use std::path::Path;

use anyhow::{anyhow, Result};
use hexgait_core::astar::Plan;
use hexgait_core::game::EpisodeStart;
use hexgait_core::robot::Robot;
use hexgait_core::terrain::Terrain;
use plotters::prelude::*;

const PX: u32 = 800;

fn pile_colour(z: f64, zmax: f64) -> RGBColor {
    let t = if zmax > 0.0 {
        (z / zmax).clamp(0.0, 1.0)
    } else {
        0.0
    };
    RGBColor(250 - (90.0 * t) as u8, 215 - (110.0 * t) as u8, 40)
}

fn draw_field<'a, DB: DrawingBackend>(
    terrain: &Terrain,
    area: &'a DrawingArea<DB, plotters::coord::Shift>,
) -> Result<
    ChartContext<
        'a,
        DB,
        Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>,
    >,
>
where
    DB::ErrorType: 'static,
{
    area.fill(&WHITE).map_err(|e| anyhow!("drawing: {e:?}"))?;
    let size = terrain.size();
    let mut chart = ChartBuilder::on(area)
        .margin(10)
        .build_cartesian_2d(0.0..size, 0.0..size)
        .map_err(|e| anyhow!("drawing: {e:?}"))?;
    let zmax = terrain.piles().iter().map(|p| p.top.z).fold(0.0, f64::max);
    let r_px = ((terrain.data().pile_radius / size) * (PX as f64 - 20.0)).max(2.0) as i32;
    chart
        .draw_series(terrain.piles().iter().map(|p| {
            Circle::new(
                (p.top.x, p.top.y),
                r_px,
                pile_colour(p.top.z, zmax).filled(),
            )
        }))
        .map_err(|e| anyhow!("drawing: {e:?}"))?;
    chart
        .draw_series(std::iter::once(Rectangle::new(
            [(0.0, 0.0), (size, size)],
            BLACK.stroke_width(1),
        )))
        .map_err(|e| anyhow!("drawing: {e:?}"))?;
    Ok(chart)
}

/// Writes a top view of a field.
pub fn terrain_svg(terrain: &Terrain, path: &Path) -> Result<()> {
    let root = SVGBackend::new(path, (PX, PX)).into_drawing_area();
    draw_field(terrain, &root)?;
    root.present()
        .map_err(|e| anyhow!("writing {}: {e:?}", path.display()))?;
    Ok(())
}

/// Writes a top view of a plan on its field.
pub fn plan_svg(
    terrain: &Terrain,
    robot: &Robot,
    plan: &Plan,
    start: &EpisodeStart,
    target_radius: f64,
    path: &Path,
) -> Result<()> {
    let root = SVGBackend::new(path, (PX, PX)).into_drawing_area();
    let mut chart = draw_field(terrain, &root)?;
    let e = |e| anyhow!("drawing: {e:?}");
    let px_per_m = (PX as f64 - 20.0) / terrain.size();
    chart
        .draw_series(std::iter::once(Circle::new(
            (start.target.x, start.target.y),
            (target_radius * px_per_m) as i32,
            RED.stroke_width(2),
        )))
        .map_err(e)?;
    let s = start.stance.pose.position;
    chart
        .draw_series(std::iter::once(Rectangle::new(
            [(s.x - 0.02, s.y - 0.02), (s.x + 0.02, s.y + 0.02)],
            GREEN.filled(),
        )))
        .map_err(e)?;
    for st in &plan.stances {
        let outline: Vec<(f64, f64)> = robot.outline(&st.pose).iter().map(|p| (p.x, p.y)).collect();
        chart
            .draw_series(std::iter::once(PathElement::new(
                outline,
                BLUE.mix(0.5).stroke_width(1),
            )))
            .map_err(e)?;
        chart
            .draw_series(
                st.feet
                    .iter()
                    .map(|f| Circle::new((f.x, f.y), 3, RED.filled())),
            )
            .map_err(e)?;
    }
    let com: Vec<(f64, f64)> = plan
        .stances
        .iter()
        .map(|s| (s.pose.position.x, s.pose.position.y))
        .collect();
    chart
        .draw_series(std::iter::once(PathElement::new(
            com.clone(),
            RED.stroke_width(2),
        )))
        .map_err(e)?;
    chart
        .draw_series(com.iter().map(|&c| Circle::new(c, 2, RED.filled())))
        .map_err(e)?;
    root.present()
        .map_err(|e| anyhow!("writing {}: {e:?}", path.display()))?;
    Ok(())
}

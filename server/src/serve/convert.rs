//! Requests in, validated against the served model's spec; responses out.
//! Every check names the field it rejects.

use super::Limits;
use super::backend::{ModelInfo, PlanDone};
use super::error::ServeError;
use super::pb;
use crate::policy::encoders::ObservationConfig;
use crate::policy::normalizer::Limits as Range;
use crate::policy::packed::WeightPrecision;
use crate::policy::{Observation, Sampler};

/// How far outside its training range a state value may lie, in widths of that range (at least
/// 1 unit wide: a dimension that hardly varied in the data, a gripper at 0.997-1.0, must not
/// refuse ordinary values). Further out the normalised input is nothing the model has seen, and
/// near f32::MAX the arithmetic overflows: plans of ±inf and an action that no longer depends
/// on the state. Such values are refused, not clamped, so a client's unit or indexing bug shows
/// up as an error.
pub const STATE_RANGE_MARGIN: f32 = 10.0;

/// The values accepted for a dimension whose training range is `[lo, hi]`.
pub fn accepted_range(lo: f32, hi: f32) -> (f32, f32) {
    let margin = STATE_RANGE_MARGIN * (hi - lo).max(1.0);
    (lo - margin, hi + margin)
}

/// Episode ids: 1..=128 printable ASCII characters.
pub fn episode_id(id: &str) -> Result<String, ServeError> {
    if id.is_empty() || id.len() > 128 || !id.bytes().all(|b| b.is_ascii_graphic()) {
        return Err(ServeError::invalid(
            "episode_id",
            "must be 1-128 printable ASCII characters",
        ));
    }
    Ok(id.to_owned())
}

/// Checks an instruction's text (its token count is checked when it is encoded).
pub fn instruction(text: &str, limits: &Limits, field: &str) -> Result<String, ServeError> {
    let t = text.trim();
    if t.is_empty() {
        return Err(ServeError::invalid(field, "is empty"));
    }
    if t.len() > limits.max_instruction_bytes {
        return Err(ServeError::invalid(
            field,
            format!(
                "is {} bytes, at most {} are allowed",
                t.len(),
                limits.max_instruction_bytes
            ),
        ));
    }
    Ok(t.to_owned())
}

/// Checks a request's encoded size against `max_message_bytes` (the transport refuses only
/// messages over 4× it, so the handler names the limit for the rest).
pub fn message_size(size: usize, limits: &Limits) -> Result<(), ServeError> {
    if size > limits.max_message_bytes {
        return Err(ServeError::invalid(
            "observation",
            format!(
                "the request is {size} bytes, at most {} are allowed",
                limits.max_message_bytes
            ),
        ));
    }
    Ok(())
}

/// The served model's description, with the limits clients must respect.
pub fn policy_info(info: &ModelInfo, limits: &Limits) -> pb::PolicyInfo {
    let m = &info.model;
    pb::PolicyInfo {
        model_id: info.model_id.clone(),
        checkpoint_sha256: info.sha256.clone(),
        server_version: env!("CARGO_PKG_VERSION").into(),
        observation: Some(pb::ObservationSpec {
            kind: m.observation.kind().name().into(),
            shape: m.observation.shape().iter().map(|&d| d as u32).collect(),
            dtype: m.observation.kind().dtype().name().into(),
            encoder: match &m.observation {
                ObservationConfig::Image(c) => c.encoder.name(),
                ObservationConfig::State { .. } => String::new(),
            },
        }),
        action: Some(pb::ActionSpec {
            dim: m.action_dim as u32,
            low: m.action_low.clone(),
            high: m.action_high.clone(),
        }),
        horizon: m.horizon as u32,
        replan_every: m.replan_every as u32,
        num_skills: m.num_skills() as u32,
        planner: m.planner.name().into(),
        diffusion_steps: m.diffusion.schedule.timesteps as u32,
        default_sampler: Some(sampler_to_pb(m.diffusion.sampler)),
        guidance_weight: m.diffusion.guidance_weight as f32,
        language_encoder: info.provenance.language_encoder.name.clone(),
        training_instructions: info.provenance.instructions.clone(),
        limits: Some(pb::Limits {
            max_episodes: limits.max_episodes as u32,
            episode_idle_ttl_ms: limits.episode_ttl.as_millis() as u64,
            max_instruction_bytes: limits.max_instruction_bytes as u32,
            max_instruction_tokens: info.max_tokens as u32,
            max_batch_size: limits.max_batch_size as u32,
            max_message_bytes: limits.max_message_bytes as u64,
            max_in_flight: limits.max_in_flight as u32,
        }),
        weights: match info.weights {
            WeightPrecision::F32 => "f32",
            WeightPrecision::Bf16 => "bf16",
        }
        .into(),
    }
}

/// The sampler override, if any; DDIM may take at most `max_steps` (the schedule's length).
pub fn sampler(s: Option<&pb::Sampler>, max_steps: usize) -> Result<Option<Sampler>, ServeError> {
    Ok(match s.and_then(|s| s.kind.as_ref()) {
        None => None,
        Some(pb::sampler::Kind::Ddpm(d)) => {
            let steps = d.steps as usize;
            if steps > max_steps {
                return Err(ServeError::invalid(
                    "sampler.ddpm.steps",
                    format!("must be in 0..={max_steps} (0: every step), got {steps}"),
                ));
            }
            Some(Sampler::Ddpm {
                steps: (steps > 0).then_some(steps),
            })
        }
        Some(pb::sampler::Kind::Ddim(d)) => {
            let steps = d.steps as usize;
            if steps == 0 || steps > max_steps {
                return Err(ServeError::invalid(
                    "sampler.ddim.steps",
                    format!("must be in 1..={max_steps}, got {steps}"),
                ));
            }
            Some(Sampler::Ddim { steps })
        }
    })
}

/// The observation, checked against the model's observation spec.
pub fn observation(
    o: Option<&pb::Observation>,
    info: &ModelInfo,
) -> Result<Observation, ServeError> {
    let kind = o
        .and_then(|o| o.kind.as_ref())
        .ok_or_else(|| ServeError::invalid("observation", "is missing"))?;
    match (&info.model.observation, kind) {
        (ObservationConfig::State { dim }, pb::observation::Kind::State(s)) => {
            if s.values.len() != *dim {
                return Err(ServeError::invalid(
                    "observation.state.values",
                    format!("has {} values, the model needs {dim}", s.values.len()),
                ));
            }
            if let Some(i) = s.values.iter().position(|v| !v.is_finite()) {
                return Err(ServeError::invalid(
                    "observation.state.values",
                    format!("value {i} is {} (NaN/Inf)", s.values[i]),
                ));
            }
            if let Some(range) = &info.state_range {
                within_range(&s.values, range)?;
            }
            Ok(Observation::State(s.values.clone()))
        }
        (ObservationConfig::Image(c), pb::observation::Kind::Image(img)) => {
            let (w, h) = (img.width as usize, img.height as usize);
            if (h, w) != (c.height, c.width) {
                return Err(ServeError::invalid(
                    "observation.image",
                    format!("is {w}x{h}, the model needs {}x{}", c.width, c.height),
                ));
            }
            let rgb = match pb::image::Encoding::try_from(img.encoding) {
                Ok(pb::image::Encoding::Rgb8) => {
                    if img.data.len() != w * h * 3 {
                        return Err(ServeError::invalid(
                            "observation.image.data",
                            format!(
                                "has {} bytes, {w}x{h} RGB8 needs {}",
                                img.data.len(),
                                w * h * 3
                            ),
                        ));
                    }
                    img.data.clone()
                }
                Ok(pb::image::Encoding::Png) => decode_png(&img.data, w, h)?,
                Err(_) => {
                    return Err(ServeError::invalid(
                        "observation.image.encoding",
                        format!("unknown value {}", img.encoding),
                    ));
                }
            };
            Ok(Observation::Image {
                height: h,
                width: w,
                rgb,
            })
        }
        (cfg, _) => Err(ServeError::invalid(
            "observation",
            format!("this model takes {} observations", cfg.kind().name()),
        )),
    }
}

/// Refuses a state with a value far outside its dimension's training range (see
/// [`STATE_RANGE_MARGIN`]), naming the dimension and the range accepted.
fn within_range(values: &[f32], range: &Range) -> Result<(), ServeError> {
    let dims = values.iter().zip(range.lo.iter().zip(&range.hi));
    for (i, (&v, (&lo, &hi))) in dims.enumerate() {
        let (min, max) = accepted_range(lo, hi);
        if !(min..=max).contains(&v) {
            return Err(ServeError::invalid(
                "observation.state.values",
                format!(
                    "value {i} is {v:e}, outside [{min}, {max}], the range accepted for dimension \
                     {i} (its training range [{lo}, {hi}] widened on each side by \
                     {STATE_RANGE_MARGIN}× its width, or by {STATE_RANGE_MARGIN} if it is \
                     narrower than 1)"
                ),
            ));
        }
    }
    Ok(())
}

/// Decodes a PNG to RGB8, refusing anything but a `w×h` 8-bit RGB or RGBA image.
fn decode_png(data: &[u8], w: usize, h: usize) -> Result<Vec<u8>, ServeError> {
    let bad = |r: String| ServeError::invalid("observation.image.data", r);
    let mut dec = png::Decoder::new_with_limits(
        std::io::Cursor::new(data),
        png::Limits {
            bytes: w * h * 4 + 1024,
        },
    );
    dec.set_transformations(png::Transformations::EXPAND | png::Transformations::STRIP_16);
    let mut reader = dec
        .read_info()
        .map_err(|e| bad(format!("is not a valid PNG: {e}")))?;
    let (pw, ph) = (reader.info().width as usize, reader.info().height as usize);
    if (pw, ph) != (w, h) {
        return Err(bad(format!(
            "PNG is {pw}x{ph}, but width/height say {w}x{h}"
        )));
    }
    let mut buf = vec![
        0;
        reader
            .output_buffer_size()
            .ok_or_else(|| bad("PNG too large".into()))?
    ];
    let frame = reader
        .next_frame(&mut buf)
        .map_err(|e| bad(format!("is not a valid PNG: {e}")))?;
    let px = &buf[..frame.buffer_size()];
    match frame.color_type {
        png::ColorType::Rgb => Ok(px.to_vec()),
        png::ColorType::Rgba => Ok(px
            .chunks_exact(4)
            .flat_map(|p| [p[0], p[1], p[2]])
            .collect()),
        png::ColorType::Grayscale => Ok(px.iter().flat_map(|&g| [g, g, g]).collect()),
        other => Err(bad(format!(
            "PNG color type {other:?} is not supported (RGB, RGBA or gray)"
        ))),
    }
}

/// The reply to one step.
pub fn plan_response(
    id: &str,
    done: &PlanDone,
    info: &ModelInfo,
    seed: u64,
    total_ns: u64,
) -> pb::PlanResponse {
    let cfg = &info.model;
    let o = &done.output;
    pb::PlanResponse {
        episode_id: id.to_owned(),
        action: o.action.clone(),
        skill: Some(pb::Skill {
            index: o.skill,
            replanned: o.replanned,
        }),
        planned_latents: Some(pb::Tensor {
            // H rows for the planners, 1 (the current latent) for flat_bc.
            shape: vec![
                (o.plan.len() / cfg.observation.latent_dim()) as u32,
                cfg.observation.latent_dim() as u32,
            ],
            data: o.plan.clone(),
        }),
        step: o.episode.step - 1,
        model_id: info.model_id.clone(),
        checkpoint_sha256: info.sha256.clone(),
        seed,
        timing: Some(pb::Timing {
            queue_ns: done.queue_ns,
            encode_ns: done.stages.encode_ns,
            skill_ns: done.stages.skill_ns,
            denoise_ns: if o.replanned {
                done.stages.denoise_ns
            } else {
                0
            },
            inverse_ns: done.stages.inverse_ns,
            total_ns,
            batch_size: done.batch_size as u32,
        }),
    }
}

/// Whether every number a client could act on (the action, the plan) is finite.
pub fn all_finite(r: &pb::PlanResponse) -> bool {
    let plan = r.planned_latents.as_ref().map_or(&[][..], |t| &t.data[..]);
    r.action.iter().chain(plan).all(|v| v.is_finite())
}

/// A sampler as the API describes it.
pub fn sampler_to_pb(s: Sampler) -> pb::Sampler {
    pb::Sampler {
        kind: Some(match s {
            Sampler::Ddpm { steps } => pb::sampler::Kind::Ddpm(pb::sampler::Ddpm {
                steps: steps.unwrap_or(0) as u32,
            }),
            Sampler::Ddim { steps } => pb::sampler::Kind::Ddim(pb::sampler::Ddim {
                steps: steps as u32,
            }),
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_accepted_state_range_is_the_training_range_widened_at_least_ten_units() {
        assert_eq!(accepted_range(-1.0, 3.0), (-41.0, 43.0));
        // A dimension that hardly varied in training still accepts ordinary values.
        let (min, max) = accepted_range(0.9966, 1.0);
        assert!((min..=max).contains(&-0.42) && min > -10.0 && max < 12.0);
        let range = Range {
            lo: vec![0.9966, -1.0],
            hi: vec![1.0, 1.0],
        };
        assert!(within_range(&[-0.42, 0.5], &range).is_ok());
        let err = within_range(&[0.0, 1e38], &range).unwrap_err().to_string();
        assert!(
            err.contains("value 1 is 1e38") && err.contains("dimension 1"),
            "{err}"
        );
    }
}

//! Instruction grounding (`language.ground_to_training`, off by default): an instruction the
//! model was not trained on is planned as the nearest training instruction — by the cosine of
//! the frozen encoder's pooled sentence embeddings — among those with as many " and "-joined
//! parts, so a one-motion phrasing snaps to a one-motion instruction and a composition to a
//! composition.
//!
//! Why: the skill predictor maps unseen phrasings to the codes of other tasks ("rotate faucet
//! right" gets the faucet-left code), while the encoder's own similarity picks the right training
//! instruction for 63 of the 74 LOReL-style evaluation phrasings (docs/method.md, "Which code an
//! unseen phrasing gets").

use super::language::LanguageEncoder;

/// The separator of the parts of a composed instruction (LOReL's labels join motions with it).
const PART_SEPARATOR: &str = " and ";

/// The training instructions with their embeddings.
pub struct Grounding {
    candidates: Vec<Candidate>,
}

struct Candidate {
    text: String,
    parts: usize,
    pooled: Vec<f32>,
}

fn parts(text: &str) -> usize {
    text.split(PART_SEPARATOR).count()
}

fn dot(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

impl Grounding {
    /// Embeds every training instruction, in batches and without filling the encoder's cache.
    pub fn new(encoder: &LanguageEncoder, training: &[String]) -> anyhow::Result<Self> {
        let candidates = training
            .iter()
            .zip(encoder.pooled_many(training)?)
            .map(|(text, pooled)| Candidate {
                text: text.clone(),
                parts: parts(text),
                pooled,
            })
            .collect();
        Ok(Self { candidates })
    }

    /// The instruction to plan `text` with: itself when it is a training instruction (or there
    /// are none), else the nearest training instruction with as many parts — or the nearest of
    /// all when none has. `pooled` is `text`'s pooled embedding (L2-normalised).
    pub fn ground<'a>(&'a self, text: &'a str, pooled: &[f32]) -> &'a str {
        if self.candidates.iter().any(|c| c.text == text) {
            return text;
        }
        let n = parts(text);
        let same: Vec<&Candidate> = self.candidates.iter().filter(|c| c.parts == n).collect();
        let pool = if same.is_empty() {
            self.candidates.iter().collect()
        } else {
            same
        };
        pool.into_iter()
            .max_by(|a, b| dot(&a.pooled, pooled).total_cmp(&dot(&b.pooled, pooled)))
            .map_or(text, |c| c.text.as_str())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grounding(items: &[(&str, [f32; 2])]) -> Grounding {
        Grounding {
            candidates: items
                .iter()
                .map(|(t, v)| Candidate {
                    text: t.to_string(),
                    parts: parts(t),
                    pooled: v.to_vec(),
                })
                .collect(),
        }
    }

    #[test]
    fn snaps_to_the_nearest_with_as_many_parts() {
        let g = grounding(&[
            ("turn faucet left", [1.0, 0.0]),
            ("turn faucet right", [0.0, 1.0]),
            ("open drawer and turn faucet left", [0.6, 0.8]),
        ]);
        assert_eq!(
            g.ground("turn faucet right", &[1.0, 0.0]),
            "turn faucet right"
        );
        assert_eq!(
            g.ground("rotate tap clockwise", &[0.6, 0.8]),
            "turn faucet right"
        );
        assert_eq!(
            g.ground("pull handle and rotate tap", &[0.0, 1.0]),
            "open drawer and turn faucet left"
        );
        // No candidate with three parts: the nearest of all.
        assert_eq!(
            g.ground("a and b and c", &[0.8, 0.6]),
            "open drawer and turn faucet left"
        );
        assert_eq!(grounding(&[]).ground("anything", &[1.0, 0.0]), "anything");
    }
}

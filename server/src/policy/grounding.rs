//! Instruction grounding (`language.ground_to_training`, off by default): an instruction the
//! model was not trained on is planned as the training instruction nearest to it by the cosine of
//! the frozen encoder's pooled sentence embeddings.
//!
//! A composed instruction is grounded part by part: its parts (split at " and ", commas and
//! "then") are each snapped to the nearest one-motion training instruction and joined with
//! " and ", LOReL's own separator; when that joint instruction was trained on, it is the one
//! planned. Otherwise — and for a one-part instruction — the whole instruction snaps to the
//! nearest training instruction with as many parts (the nearest of all when none has).
//!
//! Why: the skill predictor maps unseen phrasings to the codes of other tasks ("rotate faucet
//! right" gets the faucet-left code), while the encoder's own similarity picks the right training
//! instruction for 63 of the 74 LOReL-style evaluation phrasings (docs/method.md, "Which code an
//! unseen phrasing gets"). Whole-instruction similarity misreads compositions: "slide the drawer
//! closed and then shift white mug down" is nearest to "open drawer and move white mug down",
//! and a comma-joined third part is not a part at all. Measurements: docs/grounding.md.

use std::collections::HashSet;

/// The separator of the parts of a composed instruction (LOReL's labels join motions with it).
const PART_SEPARATOR: &str = " and ";

/// The training instructions with their embeddings.
pub struct Grounding {
    candidates: Vec<Candidate>,
    training: HashSet<String>,
}

struct Candidate {
    text: String,
    parts: usize,
    pooled: Vec<f32>,
}

/// The parts of an instruction: split at " and " and commas, a leading "and"/"then" dropped. A
/// one-word part completes the part before it: "push the mug down and left" is "push the mug
/// down" and "push the mug left" (the one word takes the place of that part's last word).
fn split_parts(text: &str) -> Vec<String> {
    let mut parts: Vec<String> = Vec::new();
    for part in text.split(PART_SEPARATOR).flat_map(|p| p.split(',')) {
        let mut part = part.trim();
        while let Some(rest) = part
            .strip_prefix("and ")
            .or_else(|| part.strip_prefix("then "))
        {
            part = rest.trim_start();
        }
        if part.is_empty() {
            continue;
        }
        let completed = match (part.contains(' '), parts.last()) {
            (false, Some(before)) => before
                .rsplit_once(' ')
                .map(|(head, _)| format!("{head} {part}")),
            _ => None,
        };
        parts.push(completed.unwrap_or_else(|| part.to_owned()));
    }
    parts
}

fn dot(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

impl Grounding {
    /// `pooled` holds the training instructions' pooled embeddings (L2-normalised), in order.
    pub fn new(training: &[String], pooled: Vec<Vec<f32>>) -> Self {
        let candidates = training
            .iter()
            .zip(pooled)
            .map(|(text, pooled)| Candidate {
                text: text.clone(),
                parts: split_parts(text).len(),
                pooled,
            })
            .collect();
        Self {
            candidates,
            training: training.iter().cloned().collect(),
        }
    }

    /// The instruction to plan `text` with: itself when it is a training instruction (or there
    /// are none), else grounded as the module says. `pooled_of` gives a text's pooled embedding
    /// (L2-normalised); it is asked for `text` and, for a composition, for each part.
    pub fn ground(
        &self,
        text: &str,
        pooled_of: impl Fn(&str) -> anyhow::Result<Vec<f32>>,
    ) -> anyhow::Result<String> {
        if self.candidates.is_empty() || self.training.contains(text) {
            return Ok(text.to_owned());
        }
        let parts = split_parts(text);
        if parts.len() > 1 {
            let grounded = parts
                .iter()
                .map(|p| Ok(self.nearest(1, &pooled_of(p)?)))
                .collect::<anyhow::Result<Vec<_>>>()?;
            let joined = grounded.join(PART_SEPARATOR);
            if self.training.contains(&joined) {
                return Ok(joined);
            }
        }
        Ok(self.nearest(parts.len(), &pooled_of(text)?).to_owned())
    }

    /// The nearest candidate with `parts` parts, or the nearest of all when none has that many.
    /// Only called with at least one candidate.
    fn nearest(&self, parts: usize, pooled: &[f32]) -> &str {
        let same = self.candidates.iter().filter(|c| c.parts == parts);
        let pool: Vec<&Candidate> = if same.clone().next().is_some() {
            same.collect()
        } else {
            self.candidates.iter().collect()
        };
        pool.into_iter()
            .max_by(|a, b| dot(&a.pooled, pooled).total_cmp(&dot(&b.pooled, pooled)))
            .map_or("", |c| c.text.as_str())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    type Table = Vec<(String, Vec<f32>)>;

    fn table(items: &[(&str, &[f32])]) -> Table {
        items
            .iter()
            .map(|(t, v)| (t.to_string(), v.to_vec()))
            .collect()
    }

    fn lookup(table: &Table, text: &str) -> anyhow::Result<Vec<f32>> {
        table
            .iter()
            .find(|(k, _)| k == text)
            .map(|(_, v)| v.clone())
            .ok_or_else(|| anyhow::anyhow!("no embedding for {text:?}"))
    }

    /// A grounding over `candidates`, embeddings from `table`.
    fn grounding(candidates: &[&str], table: &Table) -> Grounding {
        let texts: Vec<String> = candidates.iter().map(|t| t.to_string()).collect();
        let pooled = texts.iter().map(|t| lookup(table, t).unwrap()).collect();
        Grounding::new(&texts, pooled)
    }

    #[test]
    fn splits_at_and_commas_and_then() {
        assert_eq!(
            split_parts("close the drawer, turn the faucet left and then move mug"),
            ["close the drawer", "turn the faucet left", "move mug"]
        );
        assert_eq!(split_parts("open drawer"), ["open drawer"]);
        assert_eq!(
            split_parts("push the white mug down and left"),
            ["push the white mug down", "push the white mug left"]
        );
    }

    #[test]
    fn one_part_snaps_to_the_nearest_one_part() {
        let t = table(&[
            ("turn faucet left", &[1.0, 0.0]),
            ("turn faucet right", &[0.0, 1.0]),
            ("open drawer and turn faucet left", &[0.6, 0.8]),
            ("rotate tap clockwise", &[0.6, 0.8]),
        ]);
        let g = grounding(
            &[
                "turn faucet left",
                "turn faucet right",
                "open drawer and turn faucet left",
            ],
            &t,
        );
        let e = |x: &str| lookup(&t, x);
        assert_eq!(
            g.ground("turn faucet right", e).unwrap(),
            "turn faucet right"
        );
        assert_eq!(
            g.ground("rotate tap clockwise", e).unwrap(),
            "turn faucet right"
        );
        let none = grounding(&[], &t);
        assert_eq!(none.ground("anything", e).unwrap(), "anything");
    }

    #[test]
    fn a_composition_is_grounded_part_by_part() {
        let t = table(&[
            ("close drawer", &[1.0, 0.0]),
            ("open drawer", &[0.8, 0.6]),
            ("move mug down", &[0.0, 1.0]),
            ("close drawer and move mug down", &[0.6, 0.8]),
            ("open drawer and move mug down", &[0.8, 0.6]),
            // As a whole nearer the wrong composition; its parts each nearest the right motion.
            (
                "slide the drawer closed and then shift mug down",
                &[0.8, 0.6],
            ),
            ("slide the drawer closed", &[0.99, 0.14]),
            ("shift mug down", &[0.1, 0.99]),
        ]);
        let g = grounding(
            &[
                "close drawer",
                "open drawer",
                "move mug down",
                "close drawer and move mug down",
                "open drawer and move mug down",
            ],
            &t,
        );
        let e = |x: &str| lookup(&t, x);
        assert_eq!(
            g.ground("slide the drawer closed and then shift mug down", e)
                .unwrap(),
            "close drawer and move mug down"
        );
    }

    #[test]
    fn an_untrained_joint_falls_back_to_the_whole() {
        let t = table(&[
            ("close drawer", &[1.0, 0.0]),
            ("move mug down", &[0.0, 1.0]),
            ("close drawer and move mug down", &[0.6, 0.8]),
            ("shut it and shut it", &[0.6, 0.8]),
            ("shut it", &[1.0, 0.0]),
            // Three parts, no three-part candidate: the nearest of all.
            ("a and b and c", &[0.0, 1.0]),
            ("a", &[0.0, 1.0]),
            ("b", &[0.0, 1.0]),
            ("c", &[0.0, 1.0]),
        ]);
        let g = grounding(
            &[
                "close drawer",
                "move mug down",
                "close drawer and move mug down",
            ],
            &t,
        );
        let e = |x: &str| lookup(&t, x);
        assert_eq!(
            g.ground("shut it and shut it", e).unwrap(),
            "close drawer and move mug down"
        );
        assert_eq!(g.ground("a and b and c", e).unwrap(), "move mug down");
    }
}

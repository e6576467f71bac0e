//! The LIBERO task-match benchmark (docs/protocol.md §1.3): which of four instructions does a
//! slot trajectory show? Everything here is shared by the head's training (`aloe train`) and the
//! horizon sweep (`sweep`): the vocabulary, the trajectories of a split, the choices with their
//! distractors, the resampling to the head's frame count, and the token ids of every
//! (trajectory, choice) sequence.
//!
//! Decisions where the protocol is silent:
//! - **Text layout.** SlotFormer's multiple-choice sequences are [question tokens, choice tokens]
//!   (docs/cjepa.md §4.3). Here the question is one fixed prompt for every sequence (stored with
//!   the head) and the choice is an instruction, so a head trained here keeps SlotFormer's layout.
//! - **Distractors** are drawn among the *distinct* instruction texts of the tasks present other
//!   than the answer's text: several LIBERO tasks share an instruction (docs/libero.md), and a
//!   distractor equal to the answer would make the question unanswerable.
//! - **The answer** is the arg-max logit; a tie with a distractor counts as wrong, so the order in
//!   which the choices are listed can never help.
//! - **Resampling** to F frames takes the frames `round(n (T − 1) / (F − 1))`, n < F (evenly
//!   spaced, first and last included; frames repeat when T < F), in integer arithmetic.

use std::collections::{BTreeSet, HashMap};

use crate::error::{bail, ensure, Context, Result};
use candle_core::{Device, Tensor};
use rand::seq::IndexedRandom;
use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::data::slots::Manifest;
use crate::eval::windows::Split;

/// The padding word, id 0 (masked as a key in the head's attention).
pub const PAD: &str = "<pad>";
/// Choices per trajectory: the answer and three distractors.
pub const CHOICES: usize = 4;
/// The question of every sequence unless `aloe train --question` says otherwise.
pub const DEFAULT_QUESTION: &str = "which task does the robot perform";

/// SlotFormer's tokenisation (docs/cjepa.md §4.6): lower case, "?" removed, split on white space.
pub(crate) fn tokenize(text: &str) -> Vec<String> {
    text.to_lowercase()
        .replace('?', "")
        .split_whitespace()
        .map(str::to_string)
        .collect()
}

/// The word of every id; id 0 is [`PAD`].
#[derive(Debug, Clone, PartialEq)]
pub struct Vocab {
    words: Vec<String>,
    ids: HashMap<String, u32>,
}

impl Vocab {
    /// PAD, then every word of `texts` in sorted order (so the ids depend only on the set of
    /// texts, not on the order the tasks are listed in).
    pub fn build<'a>(texts: impl IntoIterator<Item = &'a str>) -> Self {
        let set: BTreeSet<String> = texts.into_iter().flat_map(tokenize).collect();
        let words = std::iter::once(PAD.to_string()).chain(set).collect();
        Self::from_words(words).expect("built from distinct words with PAD first")
    }

    /// A head's saved vocabulary: PAD first, no word twice.
    pub(crate) fn from_words(words: Vec<String>) -> Result<Self> {
        ensure!(
            words.first().map(String::as_str) == Some(PAD),
            "the vocabulary must start with {PAD:?} (id 0)"
        );
        let mut ids = HashMap::new();
        for (i, w) in words.iter().enumerate() {
            if ids.insert(w.clone(), i as u32).is_some() {
                bail!("the vocabulary lists {w:?} twice");
            }
        }
        Ok(Self { words, ids })
    }

    /// Every word by id; `words()[0]` is PAD.
    pub fn words(&self) -> &[String] {
        &self.words
    }

    /// Words in the vocabulary, PAD included.
    pub fn len(&self) -> usize {
        self.words.len()
    }

    /// Never true for a built vocabulary (PAD is always there); for clippy's `len` convention.
    pub fn is_empty(&self) -> bool {
        self.words.is_empty()
    }

    /// The ids of `text`'s words, padded with PAD to `len`; an unknown word or a text longer
    /// than `len` words is an error naming the text.
    pub fn encode(&self, text: &str, len: usize) -> Result<Vec<u32>> {
        let words = tokenize(text);
        ensure!(
            words.len() <= len,
            "{text:?} has {} words, the head takes at most {len}",
            words.len()
        );
        let mut out = Vec::with_capacity(len);
        for w in &words {
            out.push(*self.ids.get(w).with_context(|| {
                format!("{text:?}: the word {w:?} is not in the head's vocabulary (was the head trained on other tasks?)")
            })?);
        }
        out.resize(len, 0);
        Ok(out)
    }
}

/// The task-match settings a head is trained with and evaluated under (saved with the head).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TaskMatchSpec {
    /// The fixed question of every sequence.
    pub question: String,
    /// Choices per trajectory (always [`CHOICES`]; recorded for readers of the file).
    pub choices: usize,
    /// The distinct instructions of the training data, sorted: the distractor pool.
    pub instructions: Vec<String>,
}

/// One whole demo of a split, with its task's instruction.
#[derive(Debug, Clone, PartialEq)]
pub struct Trajectory {
    /// The task's output file relative to the slots folder (its identity).
    pub file: String,
    /// The task's name.
    pub task: String,
    /// The demo's number: `data/demo_<i>` of the task's slot file.
    pub demo: usize,
    /// Kept frames (slots rows).
    pub frames: usize,
    /// The task's language instruction: the right answer among the choices.
    pub instruction: String,
}

/// Every demo of `split`, in manifest order (task, then demo index). A task without an
/// instruction in the manifest is an error naming it.
pub fn trajectories(m: &Manifest, split: Split) -> Result<Vec<Trajectory>> {
    let mut out = vec![];
    for t in &m.tasks {
        ensure!(
            !t.language.trim().is_empty(),
            "{}: task {} has no instruction (`language`), which the task-match benchmark needs",
            m.path.display(),
            t.file
        );
        let demos = match split {
            Split::Train => &t.train,
            Split::Test => &t.test,
        };
        for &d in demos {
            let frames = t
                .frames
                .iter()
                .find(|(i, _)| *i == d)
                .map(|&(_, f)| f)
                .with_context(|| {
                    format!(
                        "{}: {} lists demo {d} without its frame count",
                        m.path.display(),
                        t.file
                    )
                })?;
            out.push(Trajectory {
                file: t.file.clone(),
                task: t.task.clone(),
                demo: d,
                frames,
                instruction: t.language.clone(),
            });
        }
    }
    Ok(out)
}

/// The distinct instructions of the tasks in `m`, sorted; at least [`CHOICES`] of them, or an
/// error naming the manifest (every question needs three distractors that differ from it).
pub(crate) fn instruction_pool(m: &Manifest) -> Result<Vec<String>> {
    let set: BTreeSet<String> = m.tasks.iter().map(|t| t.language.clone()).collect();
    let pool: Vec<String> = set.into_iter().filter(|s| !s.trim().is_empty()).collect();
    ensure!(
        pool.len() >= CHOICES,
        "{}: the task-match benchmark needs at least {CHOICES} distinct instructions, the tasks here have {}",
        m.path.display(),
        pool.len()
    );
    Ok(pool)
}

/// The four choices of one trajectory and the position of the answer.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Choices {
    /// The four instructions in drawn order.
    pub texts: Vec<String>,
    /// Index of the right instruction in `texts`.
    pub answer: usize,
}

/// The answer and three distractors drawn from `pool` (distinct texts other than the answer's),
/// in a drawn order.
pub(crate) fn draw_choices(answer: &str, pool: &[String], rng: &mut impl Rng) -> Result<Choices> {
    let mut others: Vec<&String> = pool.iter().filter(|p| p.as_str() != answer).collect();
    others.sort();
    others.dedup();
    ensure!(
        others.len() >= CHOICES - 1,
        "the task-match benchmark needs at least {CHOICES} distinct instructions, found {} ({} and {:?})",
        others.len() + 1,
        answer,
        others
    );
    let picked: Vec<&String> = others.choose_multiple(rng, CHOICES - 1).copied().collect();
    let answer_at = rng.random_range(0..CHOICES);
    let mut texts: Vec<String> = picked.into_iter().cloned().collect();
    texts.insert(answer_at, answer.to_string());
    Ok(Choices {
        texts,
        answer: answer_at,
    })
}

/// The frames a trajectory of `t` frames is resampled to for a head of `frames` frames.
pub(crate) fn resample(t: usize, frames: usize) -> Vec<usize> {
    if t == 0 || frames == 0 {
        return vec![];
    }
    if frames == 1 {
        return vec![0];
    }
    let (num, den) = (t - 1, frames - 1);
    (0..frames)
        .map(|n| (2 * n * num + den) / (2 * den))
        .collect()
}

/// Right iff the answer's logit is strictly above every distractor's.
pub(crate) fn is_correct(logits: &[f32], answer: usize) -> bool {
    logits
        .iter()
        .enumerate()
        .all(|(i, &l)| i == answer || l < logits[answer])
}

/// Token ids of every (trajectory, choice) sequence, trajectory-major: question [B·4, Q] and
/// choice [B·4, C] as u32 tensors.
pub(crate) fn text_ids(
    vocab: &Vocab,
    question: &str,
    question_len: usize,
    choice_len: usize,
    choices: &[Choices],
    device: &Device,
) -> Result<(Tensor, Tensor)> {
    let q = vocab.encode(question, question_len)?;
    let (mut qs, mut cs) = (vec![], vec![]);
    for ch in choices {
        for text in &ch.texts {
            qs.extend_from_slice(&q);
            cs.extend(vocab.encode(text, choice_len)?);
        }
    }
    let b = choices.len() * CHOICES;
    Ok((
        Tensor::from_vec(qs, (b, question_len), device)?,
        Tensor::from_vec(cs, (b, choice_len), device)?,
    ))
}

/// Slots [T,N,D] resampled to [F,N,D] (see the module's note).
pub(crate) fn resample_slots(slots: &Tensor, frames: usize) -> Result<Tensor> {
    let t = slots.dim(0)?;
    ensure!(t > 0, "a trajectory without frames");
    let idx: Vec<u32> = resample(t, frames).into_iter().map(|i| i as u32).collect();
    let idx = Tensor::from_vec(idx, frames, slots.device())?;
    Ok(slots.index_select(&idx, 0)?)
}

/// Each trajectory's slots repeated once per choice: [B,F,N,D] → [B·4,F,N,D].
pub(crate) fn repeat_per_choice(slots: &Tensor) -> Result<Tensor> {
    let (b, f, n, d) = slots.dims4()?;
    Ok(slots
        .unsqueeze(1)?
        .broadcast_as((b, CHOICES, f, n, d))?
        .contiguous()?
        .reshape((b * CHOICES, f, n, d))?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn tokenize_follows_slotformer() {
        assert_eq!(
            tokenize("What Is the  colour?"),
            vec!["what", "is", "the", "colour"]
        );
    }

    #[test]
    fn vocab_is_sorted_with_pad_first_and_refuses_unknown_words() {
        let v = Vocab::build(["turn on the stove", "open the drawer"]);
        assert_eq!(
            v.words(),
            ["<pad>", "drawer", "on", "open", "stove", "the", "turn"]
        );
        assert_eq!(v.encode("open the drawer", 5).unwrap(), vec![3, 5, 1, 0, 0]);
        let e = v.encode("close the drawer", 5).unwrap_err().to_string();
        assert!(e.contains("\"close\""), "{e}");
        let e = v.encode("open the drawer", 2).unwrap_err().to_string();
        assert!(e.contains("3 words"), "{e}");
        assert!(Vocab::from_words(vec!["a".into()]).is_err());
        assert!(Vocab::from_words(vec![PAD.into(), "a".into(), "a".into()]).is_err());
    }

    #[test]
    fn distractors_never_equal_the_answer_and_are_distinct() {
        // the pool has the answer twice (two tasks share it) and a duplicate distractor
        let pool: Vec<String> = ["a b", "a b", "c", "d", "e", "e", "f"]
            .iter()
            .map(|s| s.to_string())
            .collect();
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let mut seen_positions = BTreeSet::new();
        for _ in 0..200 {
            let ch = draw_choices("a b", &pool, &mut rng).unwrap();
            assert_eq!(ch.texts.len(), CHOICES);
            assert_eq!(ch.texts[ch.answer], "a b");
            let distinct: BTreeSet<&String> = ch.texts.iter().collect();
            assert_eq!(distinct.len(), CHOICES, "{:?}", ch.texts);
            seen_positions.insert(ch.answer);
        }
        assert_eq!(seen_positions.len(), CHOICES);
        // three distinct texts in all: not enough
        let small: Vec<String> = ["a", "b", "b", "c"].iter().map(|s| s.to_string()).collect();
        assert!(draw_choices("a", &small, &mut rng).is_err());
    }

    #[test]
    fn resampling_spans_the_trajectory() {
        assert_eq!(resample(5, 5), vec![0, 1, 2, 3, 4]);
        assert_eq!(resample(21, 5), vec![0, 5, 10, 15, 20]);
        assert_eq!(resample(3, 5), vec![0, 1, 1, 2, 2]);
        assert_eq!(resample(16, 16), (0..16).collect::<Vec<_>>());
        let r = resample(37, 16);
        assert_eq!((r[0], r[15]), (0, 36));
        assert!(r.windows(2).all(|w| w[0] < w[1]));
    }

    #[test]
    fn ties_count_as_wrong() {
        assert!(is_correct(&[0.1, 0.5, 0.2, 0.3], 1));
        assert!(!is_correct(&[0.5, 0.5, 0.2, 0.3], 1));
        assert!(!is_correct(&[0.6, 0.5, 0.2, 0.3], 1));
    }
}

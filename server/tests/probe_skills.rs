//! The instruction-sensitivity probe on the synthetic left/right model, whose two instructions
//! must get different skills from the very same history.

mod common;

use skilldiffuser::policy::checkpoint;
use skilldiffuser::probe::{dataset_histories, frequent_instructions, probe};
use skilldiffuser::train::dataset::Dataset;

#[test]
fn the_left_right_model_listens_to_its_instructions() {
    let (tmp, dir) = common::trained();
    let model = checkpoint::load(dir).unwrap().model;
    let ds = Dataset::open(&tmp.path().join("model-data")).unwrap();
    let instructions = frequent_instructions(&ds, 12);
    assert_eq!(instructions.len(), 2, "{instructions:?}");
    let histories = dataset_histories(&model, &ds, 32, 1).unwrap();
    let r = probe(&model, &common::encoder(), &histories, &instructions).unwrap();
    eprintln!("{r:?}");
    // Measured: the code changes with the instruction in 81% of the histories, NMI 0.49,
    // sensitivity 0.57 (a model that ignores the instruction scores 0, 0 and ~0.05).
    assert!(
        r.code_changes > 0.6,
        "the code follows the instruction: {r:?}"
    );
    assert!(r.instruction_code_nmi > 0.3, "{r:?}");
    assert!(r.sensitivity > 0.2, "{r:?}");
    // Negative control: the same instruction twice moves nothing.
    let same = vec![instructions[0].clone(), instructions[0].clone()];
    let r = probe(&model, &common::encoder(), &histories, &same).unwrap();
    assert_eq!(r.sensitivity, 0.0);
    assert_eq!(r.code_changes, 0.0);
}

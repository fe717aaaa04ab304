"""Every fault class the toolkit guarantees against, and the tests behind it (docs/guarantees.md).

Each entry names a fault and the ``FILE::TEST`` nodes that reproduce it through the real code.
``tests/test_fault_matrix.py`` checks that every node still exists, so a renamed or deleted test
cannot leave a guarantee unbacked; those in the slow tier run in ``.ci/run``'s whole ``-m slow``
pass after the default tier. ``python tests/fault_matrix.py`` prints the matrix.
"""

from __future__ import annotations

F = "tests/mgdata_tests/test_validate_faults.py"
F2 = "tests/mgdata_tests/test_faults_round2.py"
D = "tests/test_disk_faults.py"
R = "tests/mgrobot_tests/test_robot_faults.py"
M = "tests/mgmodel_tests/test_model_faults.py"
C = "tests/mgmodel_tests/test_checkpoint_integrity.py"
U = "tests/mgrobot_tests/test_unplaceable.py"
RS = "tests/mgrobot_tests/test_resume_states.py"

MATRIX: dict[str, list[str]] = {
    "an output that is an input is refused": [
        f"{F}::test_an_output_that_is_an_input_is_always_refused",
        f"{R}::test_evaluate_outputs_fail_before_any_simulation",
    ],
    "a deleted or damaged chunk is found, and readers refuse it": [
        f"{F}::test_deleted_pre_rgb_chunk_folder",
    ],
    "a chunk marked absent inside a shard file's index is found, and readers refuse it": [
        f"{F2}::test_an_absent_inner_chunk_is_invalid_and_every_reader_refuses_it",
        f"{F2}::test_a_damaged_shard_index_is_invalid_for_its_samples_only",
    ],
    "a checksum error is one line, with no asyncio noise after it": [
        f"{F2}::test_a_checksum_error_is_one_line_on_every_reading_verb",
    ],
    "a full disk or read-only file system is one line and leaves nothing": [
        f"{D}::test_a_full_disk_is_one_line_and_leaves_nothing",
        f"{D}::test_a_read_only_file_system_is_one_line_before_any_work",
        f"{D}::test_training_onto_a_full_disk_is_one_line",
        f"{D}::test_a_rerun_recording_onto_a_full_disk_is_one_line",
        f"{D}::test_replay_frames_onto_a_full_disk_is_one_line_and_leaves_no_picture",
        f"{D}::test_a_trial_recording_onto_a_full_disk_leaves_no_temporary",
        f"{D}::test_results_onto_a_nearly_full_disk_leave_neither_file",
        f"{D}::test_evaluate_recording_onto_a_full_disk_is_one_line_and_leaves_nothing",
        f"{F2}::test_migrate_on_a_full_disk_names_the_cause",
    ],
    "a run that fails leaves nothing it created": [
        "tests/mgmodel_tests/test_run_outputs.py::test_a_run_refusing_a_damaged_shard_leaves_nothing_it_created",
        "tests/mgrobot_tests/test_replay.py::test_frames_are_all_or_none_in_an_existing_folder",
        f"{C}::test_evaluate_failing_after_its_outputs_were_claimed_leaves_no_folder_it_made",
    ],
    "a cut log is named as cut": [
        f"{F2}::test_migrate_of_a_cut_current_log_names_the_truncation",
        f"{F}::test_a_truncated_v1_0_mcap_is_recovered_by_one_command",
    ],
    "a killed collector or resume leaves a valid, resumable collection": [
        f"{R}::test_second_writer_is_refused_and_a_killed_collection_resumes_to_a_clean_folder",
        f"{RS}::test_a_resume_killed_three_times_leaves_a_valid_resumable_record",
        f"{RS}::test_a_record_left_by_the_earlier_repair_line_resumes",
        f"{RS}::test_a_busy_folder_is_refused_as_its_lock_even_where_its_record_does_not_pass",
        f"{RS}::test_sigkilled_resumes_three_times_in_a_row_then_resume_to_the_exact_count",
    ],
    "a damaged checkpoint is refused in one line naming the member": [
        f"{C}::test_a_flipped_weight_byte_is_refused_naming_the_file_and_the_member",
        f"{C}::test_predict_with_a_damaged_checkpoint_is_one_line_and_writes_nothing",
        f"{C}::test_validate_takes_a_checkpoint_ok_or_invalid_naming_the_damage",
        f"{C}::test_validate_calls_a_cut_checkpoint_invalid",
        f"{C}::test_a_pickled_object_is_named_in_a_whole_message",
        f"{C}::test_weights_that_do_not_fit_say_which_shortened_at_a_word",
    ],
    "a bad maps file beside a recording is one line": [
        "tests/mgrobot_tests/test_replay.py::test_replay_with_a_bad_maps_file_is_one_line_and_writes_nothing",
    ],
    "requests past the machine are refused before the work": [
        f"{R}::test_workers_are_bounded_by_memory_and_samples_by_disk",
        f"{M}::test_counts_past_the_machine_are_refused",
        "tests/mgrobot_tests/test_disk_estimate.py::"
        "test_a_randomized_collection_too_big_for_the_disk_is_refused_up_front",
        "tests/mgrobot_tests/test_disk_estimate.py::test_the_estimate_is_above_a_real_collection_and_not_far_above",
        f"{C}::test_predict_native_refuses_an_image_too_large_to_infer_naming_the_largest_that_fits",
    ],
    "an object that cannot be placed never ends a run": [
        f"{U}::test_a_flat_object_whose_frame_lies_off_it_is_in_view_upside_down",
        f"{U}::test_an_unplaceable_object_costs_its_attempts_and_the_evaluation_goes_on",
        f"{U}::test_a_collector_skips_an_unplaceable_trial_and_draws_the_next",
        f"{U}::test_a_collection_skips_an_unplaceable_trial_and_reaches_its_count",
        f"{U}::test_evaluate_on_ray_goes_on_past_an_unplaceable_object",
    ],
}

def nodes() -> list[str]:
    return [node for tests in MATRIX.values() for node in tests]


if __name__ == "__main__":
    for fault, tests in MATRIX.items():
        print(f"{fault}:\n  " + "\n  ".join(tests))

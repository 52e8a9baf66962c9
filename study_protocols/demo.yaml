# A few minutes to try the app: one practice episode, then three short rounds (A, B, C), a short
# questionnaire after each round and a ranking at the end.
# Docs: docs/protocols.md. Validate with: ida-study protocol check study_protocols/demo.yaml
name: demo
version: "1.0"
title: IDA Study demo
steps_per_second: 50
step_limit: 750           # 15 s per episode
countdown_s: 1.0
show_interventions: true  # a demo may show when the assistant takes over

conditions:
  - id: pilot_only
    label: A
    mode: pilot
  - id: copilot
    label: B
    mode: copilot
    gamma: 0.2
  - id: ida
    label: C
    mode: ida
    gamma: 0.2

blocks_per_condition: 1
episodes_per_block: 2
counterbalancing: williams
participant_id_param: PROLIFIC_PID

flow:
  - kind: consent
    text: |
      ## Demo consent page

      This is a **demo** of IDA Study. In a real study this page explains the study, what is
      recorded and the participant's rights. Press **I agree** to continue.
  - kind: text
    id: instructions
    title: How to fly
    text: |
      Land the spacecraft on the pad between the flags. **Up arrow / W**: main engine.
      **Left / right arrows / A / D**: side engines. A gamepad works too.

      You fly one practice episode alone, then three short rounds with assistants A, B and C.
  - kind: input_check
  - kind: practice
    episodes: 1
  - kind: blocks
    after_each_block:
      id: block
      title: About this round
      items:
        - id: ease
          text: Landing the spacecraft was easy.
        - id: control
          text: I felt in control of the spacecraft.
  - kind: questionnaire
    id: final
    title: Comparing the assistants
    items:
      - id: ranking
        kind: ranking
        text: Rank the assistants from best (top) to worst (bottom).
      - id: comments
        kind: text
        text: Any comments? (optional)
  - kind: completion
    code: DEMO-DONE
    message: That is the whole demo. Thank you!
